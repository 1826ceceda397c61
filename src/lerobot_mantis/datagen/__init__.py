"""Writing datasets: scripted-expert recordings of the Fetch and Meta-World envs (LeRobotDataset) and scene-QA
conversations rendered from Fetch scenes. Nothing here imports model code."""
