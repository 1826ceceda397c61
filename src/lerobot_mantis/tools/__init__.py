"""Command-line tools over trained policies: `mantis-push`, `mantis-convert-official`, `mantis-foresight`,
`mantis-eval`, and the helpers that run and plot `lerobot-train` / `lerobot-eval` for the examples and benchmarks.
Nothing else in the package imports this subpackage."""
