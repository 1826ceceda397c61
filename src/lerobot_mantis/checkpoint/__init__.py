"""What a saved Mantis checkpoint holds: the checks a folder must pass before it loads, and its model card."""
