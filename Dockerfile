# EchoTrack serving image: the base install only (numpy, onnxruntime, fastapi, uvicorn, opencv-headless,
# soundfile; no torch), the bundled default model (echotrack/models/default: manifest.json + ONNX graphs,
# and the demo clip), a non-root user, a health check.
#
#   docker build -t echotrack .
#   docker run -e ECHOTRACK_API_KEY=... -p 8000:8000 echotrack    # the service on port 8000, behind the key
#   docker run -e ECHOTRACK_ALLOW_NO_KEY=1 -p 127.0.0.1:8000:8000 echotrack   # no key: on the host's loopback
#   docker run -v $PWD/out:/out echotrack demo --out /out
#
# The service refuses to start on the image's 0.0.0.0 bind without an API key (ECHOTRACK_API_KEY, or
# ECHOTRACK_API_KEY_FILE for a mounted secret) unless ECHOTRACK_ALLOW_NO_KEY=1 opts out. Browser pages
# from other origins are refused unless listed in ECHOTRACK_ALLOWED_ORIGINS.
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1

# libglib: OpenCV's (headless) video I/O.
RUN apt-get update && apt-get install -y --no-install-recommends libglib2.0-0 && rm -rf /var/lib/apt/lists/*

WORKDIR /app
# Only the torch-free packages: the CLI and shared logic (with the bundled model), the service, the
# drawing helpers of the clients that `echotrack demo` uses. model/ and export/ need torch: not copied.
COPY pyproject.toml README.md ./
COPY echotrack ./echotrack
COPY service ./service
COPY clients ./clients
RUN pip install . && rm -rf /app/build

RUN useradd --create-home --uid 10001 echotrack
USER echotrack
WORKDIR /home/echotrack

# Inside the container the service listens on every interface; outside it is what -p publishes. That
# bind needs an API key or ECHOTRACK_ALLOW_NO_KEY=1 (see the top of this file).
ENV ECHOTRACK_HOST=0.0.0.0 \
    ECHOTRACK_PORT=8000
EXPOSE 8000
HEALTHCHECK --interval=30s --timeout=5s --start-period=30s --retries=3 \
    CMD ["python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/healthz', timeout=4)"]

ENTRYPOINT ["echotrack"]
CMD ["serve"]
