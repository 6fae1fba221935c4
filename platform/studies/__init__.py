"""Studies: the paper's experiments as study files, their steps and their estimated time."""
