"""Real recordings: dataset loaders and windows for training, importers of ADVIO / Aalto folders to bags."""
