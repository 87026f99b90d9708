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
# The service runs as the unprivileged user rdmp. The sources stay root's; numba's cache goes to a
# folder of its own that rdmp owns, so the compile below, run as rdmp, writes what every start reads.
ENV NUMBA_CACHE_DIR=/app/.numba-cache
RUN useradd --create-home --uid 10001 rdmp && mkdir -p /data "$NUMBA_CACHE_DIR" \
    && chown rdmp:rdmp /data "$NUMBA_CACHE_DIR" && chmod 0755 /app/docker/entrypoint.sh
USER rdmp
# Compile the numba kernels into the image (else the first start compiles the planning's, 20-30 s, and
# the first retraining the training's, ~16 s). Run from /app as the CMD runs: `python -m` puts the
# working directory first on sys.path, so the container imports /app's sources, and numba keys its
# cache by the source file (the console script would compile the site-packages copy, which the server
# never imports).
RUN python -m reactive_dmp.cli compile
# Back to root for the entry point only: it gives /data to rdmp (a volume an older, root-run image
# made holds root's files) and runs the command as rdmp (docker/entrypoint.sh).
USER root
ENTRYPOINT ["/app/docker/entrypoint.sh"]
VOLUME /data
EXPOSE 8000 8080
HEALTHCHECK --interval=30s --timeout=5s --start-period=60s --retries=3 \
  CMD python -c "import urllib.request,sys; sys.exit(0 if urllib.request.urlopen('http://127.0.0.1:8000/healthz', timeout=4).status == 200 else 1)"
CMD ["python", "-m", "server", "--scene", "--host", "0.0.0.0", "--port", "8000"]
