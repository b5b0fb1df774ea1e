#!/usr/bin/env bash
# Build the images compose.yaml runs, on a machine with no image registry (also fine with one):
#   localhost/aba-base:bookworm   a Debian bookworm rootfs made by mmdebstrap: python3, venv
#   localhost/aba-zenohd:1.10.2   that base with the cargo-built zenohd as its entrypoint
#   localhost/aba:sim             ./Dockerfile, EXTRAS=sim and Mesa's EGL: the simulator
#   localhost/aba:slim            ./Dockerfile, EXTRAS="vision console": detector, matchers, expert
#   localhost/aba:policy          ./Dockerfile, EXTRAS=serve (OpenVINO, ONNX Runtime): the policy
# None has torch. compose mounts checkpoints/; the policy serves checkpoints/<task>/onnx/, which
# this script exports first with the project's venv (.venv, which has torch: `make venv`).
#
# Usage: deploy/images.sh [--engine podman|docker] [--zenohd PATH] [--mirror URL] [--rebuild-base]
#                         [--report FILE]   (FILE: JSON of each image's size and build time)
# (PYTHON: the interpreter that exports, default .venv/bin/python; on a sandboxed machine podman may
# need CONTAINERS_CONF=deploy/podman/containers.conf)
# The base is made once (mmdebstrap, ~150 s; kept until --rebuild-base). The host's CA bundle goes
# to pip inside the build as the secret pip_ca, for a package index that needs it.
# Prints each image's size at the end.
set -euo pipefail
cd "$(dirname "$0")/.."

engine=""; zenohd=""; mirror=""; rebuild_base=0; report=""
while [ $# -gt 0 ]; do
  case "$1" in
    --engine) engine="$2"; shift 2 ;;
    --zenohd) zenohd="$2"; shift 2 ;;
    --mirror) mirror="$2"; shift 2 ;;
    --rebuild-base) rebuild_base=1; shift ;;
    --report) report="$2"; shift 2 ;;
    -h|--help) sed -n '2,16p' "$0"; exit 0 ;;
    *) echo "deploy/images.sh: unknown option $1 (see --help)" >&2; exit 2 ;;
  esac
done
engine="${engine:-$(command -v podman >/dev/null && echo podman || echo docker)}"
command -v "$engine" >/dev/null || { echo "deploy/images.sh: no $engine here" >&2; exit 2; }
zenohd="${zenohd:-${ABA_CACHE:-$HOME/.cache/aba}/zenohd-1.10.2/bin/zenohd}"
[ -x "$zenohd" ] || { echo "deploy/images.sh: no zenohd at $zenohd (cargo install zenohd --version 1.10.2 --locked)" >&2; exit 2; }
mirror="${mirror:-http://deb.debian.org/debian}"
ca=/etc/ssl/certs/ca-certificates.crt
work="$(mktemp -d)"
trap 'rm -rf "$work"' EXIT

if [ "$rebuild_base" = 1 ] || ! "$engine" image inspect localhost/aba-base:bookworm >/dev/null 2>&1; then
  command -v mmdebstrap >/dev/null || { echo "deploy/images.sh: mmdebstrap is needed for the base image" >&2; exit 2; }
  echo "== base: Debian bookworm rootfs (mmdebstrap)"
  mmdebstrap --quiet --variant=apt --include=python3,python3-venv,ca-certificates \
    --dpkgopt='path-exclude=/usr/share/doc/*' --dpkgopt='path-exclude=/usr/share/man/*' \
    --dpkgopt='path-exclude=/usr/share/locale/*' --dpkgopt='path-exclude=/usr/share/info/*' \
    --customize-hook='rm -rf "$1"/var/lib/apt/lists/* "$1"/var/cache/apt/*' \
    bookworm "$work/rootfs.tar" "$mirror"
  "$engine" import --change 'CMD ["/bin/bash"]' "$work/rootfs.tar" localhost/aba-base:bookworm >/dev/null
  rm -f "$work/rootfs.tar"
fi

echo "== router: zenohd $("$zenohd" --version 2>/dev/null | head -1 || echo 1.10.2)"
mkdir -p "$work/zenohd"
cp "$zenohd" "$work/zenohd/zenohd"
printf 'FROM localhost/aba-base:bookworm\nCOPY zenohd /usr/local/bin/zenohd\nEXPOSE 7447\nENTRYPOINT ["/usr/local/bin/zenohd"]\n' \
  > "$work/zenohd/Dockerfile"
"$engine" build --quiet -t localhost/aba-zenohd:1.10.2 "$work/zenohd" >/dev/null

echo "== the policy's networks, exported for serving without torch"
# the project's own checkpoints (checkpoints/<task>/config.json); checkpoints/lerobot/ is LeRobot's
# policy, served from LeRobot's environment, which no image carries
ckpts=(); for c in checkpoints/*/config.json; do ckpts+=("$(dirname "$c")"); done
"${PYTHON:-.venv/bin/python}" -m services.policy.export "${ckpts[@]}" --into-checkpoint

secret=()
[ -s "$ca" ] && secret=(--secret "id=pip_ca,src=$ca")
mesa="libegl1 libegl-mesa0 libgl1-mesa-dri libgles2"
built=()
for target in "sim|sim|$mesa" "slim|vision console|" "policy|serve|"; do
  IFS='|' read -r tag extras apt <<< "$target"
  echo "== localhost/aba:$tag (extras: $extras${apt:+; apt: $apt})"
  start=$(date +%s)
  "$engine" build --network host "${secret[@]}" --build-arg BASE=localhost/aba-base:bookworm \
    --build-arg EXTRAS="$extras" --build-arg APT="$apt" -t "localhost/aba:$tag" .
  echo "   built in $(( $(date +%s) - start )) s"
  built+=("localhost/aba:$tag $(( $(date +%s) - start )) $extras")
done
"$engine" images --format '{{.Repository}}:{{.Tag}} {{.Size}}' | grep -E 'localhost/aba' || true
if [ -n "$report" ]; then
  mkdir -p "$(dirname "$report")"
  for line in "${built[@]}" "localhost/aba-zenohd:1.10.2 0" "localhost/aba-base:bookworm 0"; do
    read -r tag secs extras <<< "$line"
    echo "$tag $("$engine" image inspect --format '{{.Size}}' "$tag") $secs $extras"
  done | python3 -c '
import json, subprocess, sys
rows = [l.split(maxsplit=3) for l in sys.stdin.read().splitlines()]
images = [{"tag": r[0], "bytes": int(r[1]), "build_s": int(r[2]), "extras": (r[3] if len(r) > 3 else "").split()}
          for r in rows]
commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()
json.dump({"what": "the images compose.yaml runs: size (bytes, uncompressed, as the engine reports) and build time "
                   "(s; 0: not rebuilt here)", "command": "deploy/images.sh --report " + sys.argv[1],
           "engine": sys.argv[2], "commit": commit, "images": images}, open(sys.argv[1], "w"), indent=2)
' "$report" "$engine"
  echo "wrote $report"
fi
