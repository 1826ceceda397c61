"""What happens to predicted chunks at evaluation: temporal ensembling, Mantis's adaptive temporal ensemble (ATE),
and the conditioning measures that tell whether the predictions depend on the inputs."""
