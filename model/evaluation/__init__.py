"""Evaluation: MOT files (``mot``), the TrackEval metrics (``metrics``), the PyTorch tracker that feeds them
(``inference``) and ``echotrack eval`` (``run``)."""
