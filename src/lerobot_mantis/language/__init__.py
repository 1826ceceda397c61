"""Image-text conversations for language supervision: the LLaVA-style files, the assistant-only labels, and
multiple-choice scoring of a backbone."""
