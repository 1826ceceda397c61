"""The progressive training recipe: which parts train in each stage, and the optimizer's parameter groups."""
