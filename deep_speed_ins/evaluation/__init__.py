"""The seed paper's experiments and their metrics, the filter consistency study, the figures."""
