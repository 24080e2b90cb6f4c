# EchoTrack runtime image: the base install only (numpy, onnxruntime, fastapi, uvicorn, opencv, soundfile),
# no torch. The serving entrypoint (`echotrack serve` on the bundled ONNX model) comes with the service.
FROM python:3.11-slim

RUN useradd --create-home --uid 10001 echotrack
WORKDIR /app
COPY pyproject.toml README.md ./
COPY echotrack ./echotrack
COPY model ./model
COPY export ./export
COPY service ./service
COPY clients ./clients
RUN pip install --no-cache-dir . && rm -rf /root/.cache

USER echotrack
ENTRYPOINT ["echotrack"]
CMD ["--help"]
