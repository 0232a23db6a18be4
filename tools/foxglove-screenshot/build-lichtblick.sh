#!/usr/bin/env bash
# Builds the Lichtblick web app (the open-source fork of Foxglove Studio) that shot.mjs opens
# recordings in:  tools/foxglove-screenshot/build-lichtblick.sh DIR
# DIR is a checkout of https://github.com/lichtblick-suite/lichtblick (made here at v1.28.1
# if DIR does not exist). The app lands in DIR/web/.webpack. Needs node >= 20 with corepack,
# about 3 GB of disk and 6 GB of memory; the build takes about 5 minutes on 2 cores.
#
# --old-registry: for a package registry (a mirror) that lacks the newest versions of five
# small packages Lichtblick pins. It resolves them to versions such a mirror has and points
# the older shared tsconfig at TypeScript 6's module resolution. The screenshot in the README
# was made this way; with the public registry leave it out.
set -euo pipefail
dir=${1:?usage: build-lichtblick.sh DIR [--old-registry]}
old_registry=${2:-}
if [ ! -d "$dir" ]; then
    git clone --depth 1 --branch v1.28.1 https://github.com/lichtblick-suite/lichtblick "$dir"
fi
cd "$dir"
export COREPACK_ENABLE_DOWNLOAD_PROMPT=0 PLAYWRIGHT_SKIP_BROWSER_DOWNLOAD=1 \
    ELECTRON_SKIP_BINARY_DOWNLOAD=1 HUSKY=0
bin=$(mktemp -d)
corepack enable --install-directory "$bin"
export PATH="$bin:$PATH"
if [ "$old_registry" = "--old-registry" ]; then
    export COREPACK_NPM_REGISTRY=${COREPACK_NPM_REGISTRY:-https://registry.npmjs.org}
    export YARN_ENABLE_IMMUTABLE_INSTALLS=0
    node -e '
        const fs = require("fs");
        const p = JSON.parse(fs.readFileSync("package.json"));
        Object.assign(p.resolutions, {
            "@lichtblick/eslint-plugin": "1.0.4", "@lichtblick/rosbag2-web": "1.0.0",
            "@lichtblick/rosbag2": "1.0.0", "@lichtblick/tsconfig": "1.0.0",
            "flatbuffers_reflection": "0.0.7" });
        fs.writeFileSync("package.json", JSON.stringify(p, null, 2));'
    yarn install
    sed -i 's/"moduleResolution": "node",/"moduleResolution": "bundler",/' \
        node_modules/@lichtblick/tsconfig/base.json
else
    yarn install --immutable
fi
yarn web:build:dev
echo "built: $dir/web/.webpack"
