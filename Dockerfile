# fc4dfs inference server image.
#   docker build -t fc4dfs:0.1.0 .
#   docker run --rm -p 8080:8080 fc4dfs:0.1.0      # the playground at http://localhost:8080/
# Every `serve` flag is an FC4DFS_* environment variable (see `fc4dfs serve --help`), e.g.
#   docker run -e FC4DFS_WORKERS=4 -e FC4DFS_API_KEY_FILE=/run/secrets/api-key ...
# (FC4DFS_NO_UI=true turns the playground off; its files are inside the binary.)

FROM rust:1-bookworm AS build
WORKDIR /src
COPY . .
RUN cargo build --release --locked --bin fc4dfs \
    && strip target/release/fc4dfs

FROM debian:bookworm-slim
RUN apt-get update \
    && apt-get install -y --no-install-recommends ca-certificates curl \
    && rm -rf /var/lib/apt/lists/* \
    && useradd --system --uid 10001 --user-group --no-create-home --shell /usr/sbin/nologin fc4dfs
COPY --from=build /src/target/release/fc4dfs /usr/local/bin/fc4dfs
COPY --chown=root:root models/default /opt/fc4dfs/models/default
WORKDIR /opt/fc4dfs
ENV FC4DFS_ADDR=0.0.0.0:8080 \
    FC4DFS_MODEL=/opt/fc4dfs/models/default \
    FC4DFS_LOG_FORMAT=json \
    FC4DFS_QUEUE_DEPTH=16 \
    FC4DFS_MAX_CONCURRENT=64 \
    FC4DFS_MAX_FRAMES=600 \
    FC4DFS_MAX_BATCH_ITEMS=16 \
    FC4DFS_BODY_LIMIT=16777216 \
    FC4DFS_REQUEST_TIMEOUT=120 \
    FC4DFS_DRAIN_GRACE=30 \
    FC4DFS_LOG=info
USER 10001:10001
EXPOSE 8080
STOPSIGNAL SIGTERM
HEALTHCHECK --interval=10s --timeout=3s --start-period=30s --retries=3 \
    CMD curl -fsS http://127.0.0.1:8080/health || exit 1
ENTRYPOINT ["fc4dfs"]
CMD ["serve"]
