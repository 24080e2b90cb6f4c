"""Training: the MOTR clip loss, ACTL, the matcher, the speech warm-up and the loop."""
