"""The network, one module per component of the paper (Sec. 3)."""
