# syntax=docker/dockerfile:1
# effloc's container image. The model is an input of the build, never made in it:
# serving needs no PyTorch, and no stage installs it.
#   docker build -t effloc:0.1.0 .                                   # the trained default
#   docker build --build-arg MODEL=path/to/scene.onnx -t effloc:scene .
# or mount a volume of models at /models (deploy/kubernetes/deployment.yaml does).

# Build stage: the ONNX Runtime library (from its PyPI wheel) and the release binary,
# by the same setup script CI runs (without --python or --test: no venv, no PyTorch).
FROM rust:1.95-bookworm AS build
RUN apt-get update \
 && apt-get install -y --no-install-recommends python3 python3-venv python3-pip libturbojpeg0-dev pkg-config \
 && rm -rf /var/lib/apt/lists/*
WORKDIR /src
COPY . .
RUN scripts/setup.sh

# Runtime stage: the binary, ONNX Runtime's library and one model; no toolchains.
# /models is the model repository: every *.onnx in it is a scene, reloaded when
# its file changes (mount a volume there to serve many scenes).
# deploy/runtime-check.sh assembles exactly this stage in a debootstrapped bookworm
# root and serves from it as the `effloc` user (no container engine needed).
FROM debian:bookworm-slim
# The default: the trained synthetic-room model with its scene map, as setup.sh made it.
ARG MODEL=models/effloc.onnx
RUN apt-get update \
 && apt-get install -y --no-install-recommends libturbojpeg0 \
 && rm -rf /var/lib/apt/lists/* \
 && groupadd --system --gid 10001 effloc \
 && useradd --system --uid 10001 --gid 10001 --no-create-home effloc
COPY --from=build /src/target/release/effloc /usr/local/bin/effloc
COPY --from=build /src/.cache/onnxruntime/libonnxruntime.so.1.31.1 /usr/local/lib/libonnxruntime.so
COPY --from=build /src/${MODEL} /models/effloc.onnx
ENV ORT_DYLIB_PATH=/usr/local/lib/libonnxruntime.so \
    EFFLOC_MODELS=/models \
    EFFLOC_ADDR=0.0.0.0:8080 \
    EFFLOC_GRPC_ADDR=0.0.0.0:50051 \
    EFFLOC_LOG_FORMAT=json
USER effloc
EXPOSE 8080 50051
# Liveness only: readiness (/readyz) is for the load balancer, not for restarts. The
# binary probes itself: the image carries no curl (nor any other HTTP client).
HEALTHCHECK --interval=10s --timeout=2s --start-period=30s CMD ["effloc", "probe", "http://127.0.0.1:8080/livez"]
STOPSIGNAL SIGTERM
ENTRYPOINT ["effloc"]
CMD ["serve"]
