# syntax=docker/dockerfile:1
# Multi-stage build of the cardiofuse service.
FROM rust:1.95-bookworm AS build
WORKDIR /src
COPY Cargo.toml Cargo.lock ./
COPY src ./src
COPY migrations ./migrations
COPY openapi ./openapi
# the /ui/ page and its vendored niivue bundle are embedded in the binary (src/service/ui.rs)
COPY ui ./ui
# Cargo.toml declares the benches: the manifest does not load without them
COPY benches ./benches
RUN cargo build --release --locked --bin cardiofuse \
 && strip target/release/cardiofuse

# The ONNX Runtime shared library the segmentation U-Nets run on (ort
# load-dynamic), from the same PyPI wheel scripts/setup.sh installs.
FROM python:3.11-slim-bookworm AS onnxruntime
RUN pip install --no-cache-dir --target /ort onnxruntime==1.31.1 \
 && cp /ort/onnxruntime/capi/libonnxruntime.so.1.31.1 /libonnxruntime.so.1.31.1

FROM debian:bookworm-slim AS runtime
RUN apt-get update \
 && apt-get install -y --no-install-recommends ca-certificates curl \
 && rm -rf /var/lib/apt/lists/* \
 && groupadd --system --gid 10001 cardiofuse \
 && useradd --system --uid 10001 --gid cardiofuse --home-dir /data --shell /usr/sbin/nologin cardiofuse \
 && mkdir -p /data && chown cardiofuse:cardiofuse /data
COPY --from=build /src/target/release/cardiofuse /usr/local/bin/cardiofuse
COPY --from=onnxruntime /libonnxruntime.so.1.31.1 /opt/onnxruntime/libonnxruntime.so.1.31.1
COPY models /opt/cardiofuse/models
USER 10001:10001
ENV CARDIOFUSE_BIND=0.0.0.0:8080 \
    CARDIOFUSE_DATA_DIR=/data \
    CARDIOFUSE_LOG_FORMAT=json \
    ORT_DYLIB_PATH=/opt/onnxruntime/libonnxruntime.so.1.31.1 \
    CARDIOFUSE_CTA_MODEL_CARD=/opt/cardiofuse/models/cta_unet.json \
    CARDIOFUSE_SPECT_MODEL_CARD=/opt/cardiofuse/models/spect_unet.json
VOLUME ["/data"]
EXPOSE 8080
HEALTHCHECK --interval=30s --timeout=3s --start-period=10s --retries=3 \
  CMD curl -fsS http://127.0.0.1:8080/healthz || exit 1
# SIGTERM triggers graceful shutdown; allow the grace period plus margin
STOPSIGNAL SIGTERM
ENTRYPOINT ["/usr/local/bin/cardiofuse"]
CMD ["serve"]
