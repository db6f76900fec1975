"""The pipeline floor: the stages wired together, fed message by message."""
