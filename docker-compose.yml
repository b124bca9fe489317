# Scaled mode: PostgreSQL, the API, and any number of workers sharing one artifact volume.
#   REQUEST3D_SECRET_KEY=$(python -c 'import secrets;print(secrets.token_urlsafe(48))') \
#   POSTGRES_PASSWORD=... docker compose up --scale worker=4
services:
  db:
    image: postgres:16
    environment:
      POSTGRES_USER: request3d
      POSTGRES_PASSWORD: ${POSTGRES_PASSWORD:?set POSTGRES_PASSWORD}
      POSTGRES_DB: request3d
    volumes:
      - pgdata:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U request3d -d request3d"]
      interval: 5s
      timeout: 5s
      retries: 20

  api:
    build: .
    command: ["sh", "-c", "request3d db upgrade && request3d serve --host 0.0.0.0 --port 8000 --no-worker"]
    environment:
      REQUEST3D_DATABASE_URL: postgresql+psycopg://request3d:${POSTGRES_PASSWORD:?set POSTGRES_PASSWORD}@db:5432/request3d
      REQUEST3D_SECRET_KEY: ${REQUEST3D_SECRET_KEY:?set REQUEST3D_SECRET_KEY}
      REQUEST3D_DATA_DIR: /data
      REQUEST3D_ARTIFACTS_DIR: /artifacts
      REQUEST3D_PUBLIC_URL: ${REQUEST3D_PUBLIC_URL:-http://localhost:8000}
    ports:
      - "8000:8000"
    volumes:
      - artifacts:/artifacts
    depends_on:
      db:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/healthz')"]
      interval: 10s
      timeout: 5s
      retries: 10

  worker:
    build: .
    command: ["request3d", "worker"]
    environment:
      REQUEST3D_DATABASE_URL: postgresql+psycopg://request3d:${POSTGRES_PASSWORD:?set POSTGRES_PASSWORD}@db:5432/request3d
      REQUEST3D_SECRET_KEY: ${REQUEST3D_SECRET_KEY:?set REQUEST3D_SECRET_KEY}
      REQUEST3D_DATA_DIR: /data
      REQUEST3D_ARTIFACTS_DIR: /artifacts
    volumes:
      - artifacts:/artifacts
    depends_on:
      db:
        condition: service_healthy
      api:
        condition: service_healthy

volumes:
  pgdata:
  artifacts:
