# syntax=docker/dockerfile:1
# Build stage: the same setup script CI runs (ONNX Runtime library from the PyPI
# wheel, default model, release binary). Serving needs no PyTorch: the default model
# is the trained models/zoo/synthetic-room.onnx.
FROM rust:1.95-bookworm AS build
RUN apt-get update \
 && apt-get install -y --no-install-recommends python3 python3-venv python3-pip libturbojpeg0-dev pkg-config \
 && rm -rf /var/lib/apt/lists/*
WORKDIR /src
COPY . .
# To ship your own trained model, put its export at models/effloc.onnx before building.
RUN scripts/setup.sh

# Runtime stage: the binary, ONNX Runtime's library and the model; no toolchains.
FROM debian:bookworm-slim
RUN apt-get update \
 && apt-get install -y --no-install-recommends libturbojpeg0 curl \
 && rm -rf /var/lib/apt/lists/* \
 && useradd --system --uid 10001 --no-create-home effloc
COPY --from=build /src/target/release/effloc /usr/local/bin/effloc
COPY --from=build /src/.cache/onnxruntime/libonnxruntime.so.1.31.1 /usr/local/lib/libonnxruntime.so
COPY --from=build /src/models/effloc.onnx /models/effloc.onnx
ENV ORT_DYLIB_PATH=/usr/local/lib/libonnxruntime.so \
    EFFLOC_MODEL=/models/effloc.onnx \
    EFFLOC_ADDR=0.0.0.0:8080 \
    EFFLOC_GRPC_ADDR=0.0.0.0:50051 \
    EFFLOC_LOG_FORMAT=json
USER effloc
EXPOSE 8080 50051
# Liveness only: readiness (/readyz) is for the load balancer, not for restarts.
HEALTHCHECK --interval=10s --timeout=2s --start-period=30s CMD curl -fsS http://127.0.0.1:8080/livez || exit 1
STOPSIGNAL SIGTERM
ENTRYPOINT ["effloc"]
CMD ["serve"]
