# docker compose -f deploy/compose.yaml up --build
# Make a token (printed once), then send it as `Authorization: Bearer <token>`:
#   docker compose -f deploy/compose.yaml exec cardiofuse \
#     cardiofuse tokens create --tenant cardiology --role submitter
# (docs/security.md; for OIDC set CARDIOFUSE_AUTH=oidc and CARDIOFUSE_OIDC_*)
services:
  cardiofuse:
    build:
      context: ..
      dockerfile: Dockerfile
    image: cardiofuse:latest
    ports:
      - "127.0.0.1:8080:8080"
    environment:
      CARDIOFUSE_BIND: 0.0.0.0:8080
      CARDIOFUSE_DATA_DIR: /data
      # binding beyond loopback needs authentication (`none` refuses to start)
      CARDIOFUSE_AUTH: static
      # TLS in the process (no ingress in front): put tls.crt and tls.key in
      # deploy/tls/; k8s/ shows the other way, TLS at the ingress
      CARDIOFUSE_TLS_CERT: /tls/tls.crt
      CARDIOFUSE_TLS_KEY: /tls/tls.key
      CARDIOFUSE_LOG_FORMAT: json
      CARDIOFUSE_MAX_CONCURRENT_JOBS: "1"
      CARDIOFUSE_SHUTDOWN_GRACE_MS: "20000"
    volumes:
      - cardiofuse-data:/data
      - ./tls:/tls:ro
    # longer than the shutdown grace so running jobs can finish or be released
    stop_grace_period: 30s
    healthcheck:
      test: ["CMD", "curl", "-fsS", "--cacert", "/tls/tls.crt", "https://127.0.0.1:8080/readyz"]
      interval: 30s
      timeout: 3s
      start_period: 10s
      retries: 3
    restart: unless-stopped

volumes:
  cardiofuse-data:
