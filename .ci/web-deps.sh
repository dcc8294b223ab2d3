#!/usr/bin/env bash
# Browser-side test dependencies: Debian's chromium (the viewer test) and, from the npm registry, gltf-validator
# (the Khronos glTF validator, run with node) and three (the viewer's 3D library), into .cache/node/ (git-ignored).
# The tests run offline afterwards. `--build-viewer` also rebuilds the vendored viewer bundle with esbuild:
#   pipeline/report/viewer_assets/viewer.bundle.js  <-  viewer_src.js + three
set -euo pipefail
cd "$(dirname "$0")/.."
NODE_DIR=.cache/node
THREE_VERSION=0.187.0          # keep in step with pipeline/report/viewer.py THREE_VERSION
VALIDATOR_VERSION=2.0.0-dev.3.10
ESBUILD_VERSION=0.28.2
as_root() { if [ "$(id -u)" = "0" ]; then "$@"; elif command -v sudo >/dev/null 2>&1; then sudo "$@"; else return 1; fi; }

if ! command -v chromium >/dev/null 2>&1; then
    if command -v apt-get >/dev/null 2>&1 && as_root true; then
        echo "installing chromium with apt-get (for the report viewer test)"
        as_root apt-get update -qq >/dev/null
        DEBIAN_FRONTEND=noninteractive as_root apt-get install -y -qq chromium >/dev/null \
            || echo "warning: chromium could not be installed; the viewer test will skip" >&2
    else
        echo "warning: no chromium and no apt-get as root; the viewer test will skip" >&2
    fi
fi
if ! command -v node >/dev/null 2>&1 || ! command -v npm >/dev/null 2>&1; then
    if command -v apt-get >/dev/null 2>&1 && as_root true; then
        echo "installing nodejs and npm with apt-get (for the glTF validator test)"
        as_root apt-get update -qq >/dev/null
        DEBIAN_FRONTEND=noninteractive as_root apt-get install -y -qq nodejs npm >/dev/null \
            || echo "warning: node could not be installed; the glTF validator test will skip" >&2
    fi
fi
packages=("gltf-validator@$VALIDATOR_VERSION" "three@$THREE_VERSION")
[ "${1:-}" = "--build-viewer" ] && packages+=("esbuild@$ESBUILD_VERSION")
if command -v npm >/dev/null 2>&1; then
    have() { [ -f "$NODE_DIR/node_modules/$1/package.json" ] && grep -q "\"version\": \"$2\"" "$NODE_DIR/node_modules/$1/package.json"; }
    if ! have gltf-validator "$VALIDATOR_VERSION" || ! have three "$THREE_VERSION" \
        || { [ "${1:-}" = "--build-viewer" ] && ! have esbuild "$ESBUILD_VERSION"; }; then
        mkdir -p "$NODE_DIR"
        npm install --prefix "$NODE_DIR" --no-audit --no-fund --loglevel=error "${packages[@]}" >/dev/null
    fi
fi
if [ "${1:-}" = "--build-viewer" ]; then
    NODE_PATH="$PWD/$NODE_DIR/node_modules" "$NODE_DIR/node_modules/@esbuild/linux-x64/bin/esbuild" \
        pipeline/report/viewer_assets/viewer_src.js --bundle --format=iife --global-name=TCViewer --minify \
        --legal-comments=eof --log-level=warning --outfile=pipeline/report/viewer_assets/viewer.bundle.js
    cp "$NODE_DIR/node_modules/three/LICENSE" pipeline/report/viewer_assets/THREE_LICENSE
    echo "rebuilt pipeline/report/viewer_assets/viewer.bundle.js (three $THREE_VERSION)"
fi
