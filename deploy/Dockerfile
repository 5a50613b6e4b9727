# One image for every dynamite service (router, learner, actor, evaluator, watch).
# Build from the repository root:  docker build -f deploy/Dockerfile -t dynamite .
FROM rust:1.95-bookworm AS build
WORKDIR /src
COPY . .
RUN cargo build --release --locked && cp target/release/dynamite /dynamite

FROM debian:bookworm-slim
COPY --from=build /dynamite /usr/local/bin/dynamite
WORKDIR /work
ENTRYPOINT ["dynamite"]
