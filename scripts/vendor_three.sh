#!/usr/bin/env bash
# Rebuilds scanmatch/viewer/three.min.js, the part of three.js that `scanmatch view` embeds in its pages,
# from the npm registry. Run it only to change the three.js version: the built file is committed, so
# installing or testing scanmatch needs neither node nor npm.
#
# The page must work offline from one file, so three.js and its OrbitControls are bundled with esbuild
# into one classic script that defines the global THREE (only the classes the viewer uses, so the
# bundler can leave the rest out), and the viewer's own code (scanmatch/viewer/viewer.js) uses that global.
set -euo pipefail
THREE_VERSION=0.187.0
ESBUILD_VERSION=0.28.2
here="$(cd "$(dirname "$0")/.." && pwd)"
work="$(mktemp -d)"
trap 'rm -rf "$work"' EXIT
cd "$work"
npm init -y >/dev/null
npm install --silent --no-audit --no-fund "three@$THREE_VERSION" "esbuild@$ESBUILD_VERSION"
cat > entry.js <<'JS'
export {
  AmbientLight, BufferAttribute, BufferGeometry, Color, DirectionalLight, DoubleSide, Group, Mesh, MeshBasicMaterial,
  MeshLambertMaterial, PerspectiveCamera, Raycaster, Scene, SphereGeometry, Vector2, Vector3, WebGLRenderer,
} from "three";
export { OrbitControls } from "three/addons/controls/OrbitControls.js";
JS
npx esbuild entry.js --bundle --minify --format=iife --global-name=THREE --legal-comments=none \
    --outfile=three.min.js --log-level=warning
{
    echo "/* three.js r${THREE_VERSION#0.} (MIT licence, see three.LICENSE) with OrbitControls, bundled by scripts/vendor_three.sh */"
    cat three.min.js
} > "$here/scanmatch/viewer/three.min.js"
cp node_modules/three/LICENSE "$here/scanmatch/viewer/three.LICENSE"
echo "wrote scanmatch/viewer/three.min.js ($(wc -c < "$here/scanmatch/viewer/three.min.js") bytes)"
