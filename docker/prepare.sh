#!/usr/bin/env bash
# Everything `docker-compose up` needs, made where missing: a base image (the default
# one if it can be pulled, else a local one from Debian's packages), the wheels of
# coopcruise and its dependencies (built with this host's pip: a container build cannot
# reach the package index), the node image (a node's dependencies only) and, with --dask,
# the Dask workers' image (the node image and the cluster extra).
# Usage: docker/prepare.sh PYTHON [--dask]
# Prints the base image it chose on stdout.
#        docker/prepare.sh --tag   prints the node image's tag: this checkout's version and
#        place, so that two checkouts on one host do not rebuild each other's image
set -euo pipefail
cd "$(dirname "$0")/.."
tag="$(sed -n 's/^version = "\(.*\)"/\1/p' pyproject.toml)-$(pwd -P | cksum | cut -d' ' -f1)"
if [[ ${1:-} == --tag ]]; then echo "$tag"; exit 0; fi
PY=${1:?usage: docker/prepare.sh PYTHON [--dask]}
dask=${2:-}  # --dask: the Dask workers' image too (docker-compose.dask.yml)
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
mkdir -p wheelhouse/cluster
if [[ $dask == --dask ]] && [[ ! -f wheelhouse/cluster/.stamp || pyproject.toml -nt wheelhouse/cluster/.stamp ]]; then
  say "downloading the Dask workers' wheels"
  rm -f wheelhouse/cluster/*.whl
  cluster=$("$PY" -c 'import tomllib; print("\n".join(tomllib.load(open("pyproject.toml", "rb"))["project"]["optional-dependencies"]["cluster"]))')
  # shellcheck disable=SC2086
  "$PY" -m pip download --quiet --only-binary=:all: -d wheelhouse/cluster $cluster
  touch wheelhouse/cluster/.stamp
fi
rm -f wheelhouse/project/*.whl
"$PY" -m pip wheel --quiet --no-deps -w wheelhouse/project . 2>/dev/null
# each image tagged by this checkout (and `latest`: the last one built on this host, for a
# plain `docker-compose up`); the image a rebuild replaces is removed, not left dangling
build() {  # target image
  local old new
  old=$(docker image inspect -f '{{.Id}}' "$2:$tag" 2>/dev/null || true)
  docker build --quiet --target "$1" --build-arg BASE="$base" -t "$2:$tag" -t "$2:latest" . >/dev/null
  new=$(docker image inspect -f '{{.Id}}' "$2:$tag")
  if [[ -n $old && $old != "$new" ]]; then docker image rm "$old" >/dev/null 2>&1 || true; fi
}
say "building the node image coopcruise-node:$tag on $base"
build node coopcruise-node
if [[ $dask == --dask ]]; then
  say "building the Dask workers' image coopcruise-dask:$tag"
  build dask coopcruise-dask
fi
echo "$base"
