#!/usr/bin/env bash
# Builds the `dynamite` image from an already built binary, with no base image to pull: the
# binary and the shared libraries it links (as `ldd` lists them) go into a `FROM scratch` image.
# For machines without registry access; elsewhere `deploy/Dockerfile` builds from source.
#   cargo build --release && deploy/local-image.sh [target/release/dynamite]
set -euo pipefail
cd "$(dirname "$0")/.."
bin="${1:-target/release/dynamite}"
stage="$(mktemp -d)"
trap 'rm -rf "$stage"' EXIT
mkdir -p "$stage/usr/local/bin" "$stage/work/runs" "$stage/tmp"
cp "$bin" "$stage/usr/local/bin/dynamite"
# Every resolved library path, plus the dynamic loader (listed without `=>`).
for lib in $(ldd "$bin" | grep -o '/[^ ]*'); do
    mkdir -p "$stage$(dirname "$lib")"
    cp -L "$lib" "$stage$lib"
done
cat > "$stage/Dockerfile" <<'DOCKERFILE'
FROM scratch
COPY . /
WORKDIR /work
ENTRYPOINT ["/usr/local/bin/dynamite"]
DOCKERFILE
rm -f "$stage/Dockerfile.dockerignore"
docker build -q -t dynamite "$stage"
