"""PyTorch -> ONNX export of the audio encoder, backbone, Bi-FCFM fusion and decoder (issue: ONNX export)."""
