"""Evaluation: TrackEval metrics and the PyTorch tracker that feeds them."""
