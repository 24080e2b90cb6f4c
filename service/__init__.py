"""The ONNX Runtime engine and the FastAPI service. Never imports torch (ARCHITECTURE.md, invariant 1)."""
