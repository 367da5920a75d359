# regiontx on one GPU host: Redis, the API, a GPU worker, the webhook worker, the expiry-sweep
# scheduler, and Flower (optional: `docker compose --profile flower up`).
#   docker compose up -d --build
#   curl http://localhost:8000/healthz
# Settings come from the environment (or an .env file next to this one); see the README.
name: regiontx

x-regiontx-env: &regiontx-env
  REDIS_URL: redis://redis:6379/0
  REGIONTX_DATA_DIR: /data
  REGIONTX_API_KEYS: ${REGIONTX_API_KEYS:-}
  REGIONTX_WEBHOOK_SECRET: ${REGIONTX_WEBHOOK_SECRET:-}
  REGIONTX_STORAGE_URL: ${REGIONTX_STORAGE_URL:-}
  REGIONTX_S3_ENDPOINT_URL: ${REGIONTX_S3_ENDPOINT_URL:-}
  REGIONTX_RESULT_TTL: ${REGIONTX_RESULT_TTL:-604800}
  REGIONTX_MAX_ATTEMPTS: ${REGIONTX_MAX_ATTEMPTS:-3}
  REGIONTX_WEBHOOK_ALLOWED_HOSTS: ${REGIONTX_WEBHOOK_ALLOWED_HOSTS:-}

services:
  redis:
    image: redis:7.4-alpine
    # Append-only persistence so queued jobs survive a restart; never evict job records.
    command: ["redis-server", "--appendonly", "yes", "--maxmemory-policy", "noeviction"]
    volumes:
      - redis-data:/data
    healthcheck:
      test: ["CMD", "redis-cli", "ping"]
      interval: 5s
      timeout: 3s
      retries: 10
    restart: unless-stopped

  api:
    build:
      context: .
      target: api
    image: regiontx-api:latest
    environment:
      <<: *regiontx-env
    ports:
      - "8000:8000"
    volumes:
      - regiontx-data:/data
    depends_on:
      redis:
        condition: service_healthy
    restart: unless-stopped

  worker:
    build:
      context: .
      target: worker
    image: regiontx-worker:latest
    environment:
      <<: *regiontx-env
      REGIONTX_DEVICE: cuda
      # `docker stop` sends SIGTERM: make it Celery's cold shutdown, which puts the running
      # job back on the queue at once (it reruns, counting an attempt). A warm shutdown
      # would wait for a long job, get SIGKILLed, and leave it until the visibility timeout.
      REMAP_SIGTERM: SIGQUIT
    volumes:
      - regiontx-data:/data
    depends_on:
      redis:
        condition: service_healthy
    stop_grace_period: 1m
    deploy:
      resources:
        reservations:
          devices:
            - driver: nvidia
              count: 1
              capabilities: [gpu]
    restart: unless-stopped

  # Webhook deliveries wait on other people's servers: their own queue and process, so a
  # receiver that never answers delays no segmentation. Light image (no torch).
  webhooks:
    build:
      context: .
      target: api
    image: regiontx-api:latest
    command: ["regiontx", "worker", "--queues", "webhooks", "--pool", "threads", "--concurrency", "8"]
    environment:
      <<: *regiontx-env
    volumes:
      - regiontx-data:/data
    depends_on:
      redis:
        condition: service_healthy
    healthcheck:
      disable: true
    restart: unless-stopped

  # Celery beat sends the expiry sweep on schedule; exactly one per deployment.
  beat:
    build:
      context: .
      target: api
    image: regiontx-api:latest
    command: ["celery", "-A", "worker.celery_app", "beat", "-s", "/data/celerybeat-schedule"]
    environment:
      <<: *regiontx-env
    volumes:
      - regiontx-data:/data
    depends_on:
      redis:
        condition: service_healthy
    restart: unless-stopped

  flower:
    image: mher/flower:2.0
    profiles: ["flower"]
    command: ["celery", "--broker=redis://redis:6379/0", "flower", "--port=5555"]
    ports:
      - "5555:5555"
    depends_on:
      redis:
        condition: service_healthy

volumes:
  redis-data:
  regiontx-data:
