#!/usr/bin/env bash
# Everything `docker-compose up` needs, made where missing: a base image (the default
# one if it can be pulled, else a local one from Debian's packages), the wheels of
# coopcruise and its dependencies (built with this host's pip: a container build cannot
# reach the package index), and the node image. Usage: docker/prepare.sh PYTHON
# Prints the base image it chose on stdout.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${1:?usage: docker/prepare.sh PYTHON}
say() { echo "compose: $*" >&2; }
base=${COOPCRUISE_BASE_IMAGE:-}
if [[ -z $base ]]; then
  default=python:3.11-slim
  if docker image inspect "$default" >/dev/null 2>&1 || timeout 60 docker pull -q "$default" >/dev/null 2>&1; then
    base=$default
  else
    base=coopcruise-base:bookworm
    if ! docker image inspect "$base" >/dev/null 2>&1; then
      say "$default cannot be pulled: making $base from Debian's packages (about a minute, once)"
      docker/base-image.sh "$base"
    fi
  fi
fi
mkdir -p wheelhouse/deps wheelhouse/project
if [[ ! -f wheelhouse/deps/.stamp || pyproject.toml -nt wheelhouse/deps/.stamp ]]; then
  say "downloading the dependencies' wheels"
  rm -f wheelhouse/deps/*.whl
  deps=$("$PY" -c 'import tomllib; print("\n".join(tomllib.load(open("pyproject.toml", "rb"))["project"]["dependencies"]))')
  # shellcheck disable=SC2086
  "$PY" -m pip download --quiet --only-binary=:all: -d wheelhouse/deps $deps
  touch wheelhouse/deps/.stamp
fi
rm -f wheelhouse/project/*.whl
"$PY" -m pip wheel --quiet --no-deps -w wheelhouse/project . 2>/dev/null
say "building the node image on $base"
# one build (every service of docker-compose.yml names this image)
docker build --quiet --build-arg BASE="$base" -t coopcruise-node:latest . >/dev/null
echo "$base"
