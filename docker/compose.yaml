# docker compose -f docker/compose.yaml up --build   -> API http://localhost:8000/docs, scene http://localhost:8080
services:
  reactive-dmp:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    command: ["python", "-m", "server", "--scene", "--host", "0.0.0.0", "--port", "8000"]
    ports:  # the host's loopback only: the scene has no token (README, Security); widen deliberately
      - "127.0.0.1:8000:8000"
      - "127.0.0.1:8080:8080"
    environment:
      RDMP_HOST: "0.0.0.0"
      RDMP_PORT: "8000"
      RDMP_SCENE_PORT: "8080"
      RDMP_DATA_DIR: /data
      RDMP_DEFAULT_MODEL_PATH: /app/models/default.json
      # development mode: a token is generated into /data/token and printed once; for production set
      # RDMP_ENVIRONMENT=production and RDMP_TOKEN (>= 16 characters)
    volumes:
      - rdmp-data:/data
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request,sys; sys.exit(0 if urllib.request.urlopen('http://127.0.0.1:8000/healthz', timeout=4).status == 200 else 1)"]
      interval: 30s
      timeout: 5s
      start_period: 60s
      retries: 3
volumes:
  rdmp-data: {}
