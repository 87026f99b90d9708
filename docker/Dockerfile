# The demo image: the REST service (8000) and the viser scene (8080) in one process, as scripts/demo.sh.
# Build from the project root:  docker build -f docker/Dockerfile -t reactive-dmp .
FROM python:3.11-slim
ENV PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 PIP_NO_CACHE_DIR=1 \
    RDMP_HOST=0.0.0.0 RDMP_PORT=8000 RDMP_SCENE_PORT=8080 RDMP_DATA_DIR=/data \
    RDMP_DEFAULT_MODEL_PATH=/app/models/default.json
WORKDIR /app
# torch first, pinned to the CPU build (an open range pulls a multi-GB CUDA build)
RUN pip install "torch==2.13.0" --index-url https://download.pytorch.org/whl/cpu
COPY . /app
RUN pip install /app
# The service runs as an unprivileged user. It owns /data (a named volume starts with this ownership;
# a bind-mounted host folder must be writable by uid 10001) and /app, so that the compile below, run
# as that user, can write numba's cache beside the sources it reads again at every start.
RUN useradd --create-home --uid 10001 rdmp && mkdir -p /data && chown -R rdmp:rdmp /app /data
USER rdmp
# Compile the numba kernels into the image (else the first start compiles them, 20-30 s). Run from
# /app as the CMD runs: `python -m` puts the working directory first on sys.path, so the container
# imports /app's sources, and numba keys its cache by the source file (the console script would
# compile the site-packages copy, which the server never imports).
RUN python -m reactive_dmp.cli compile
VOLUME /data
EXPOSE 8000 8080
HEALTHCHECK --interval=30s --timeout=5s --start-period=60s --retries=3 \
  CMD python -c "import urllib.request,sys; sys.exit(0 if urllib.request.urlopen('http://127.0.0.1:8000/healthz', timeout=4).status == 200 else 1)"
CMD ["python", "-m", "server", "--scene", "--host", "0.0.0.0", "--port", "8000"]
