#!/usr/bin/env bash
# A local base image for the node image, from Debian's packages, for machines that cannot
# pull one: debootstrap a minimal bookworm with Python 3.11 and its venv module, then
# `docker import` it. Needs root and debootstrap. The mirror is the one this host's apt
# already uses. Usage: docker/base-image.sh [TAG] (default coopcruise-base:bookworm)
set -euo pipefail
tag=${1:-coopcruise-base:bookworm}
mirror=""
if [[ -f /etc/apt/sources.list.d/debian.sources ]]; then
  mirror=$(awk '/^URIs:/ {print $2; exit}' /etc/apt/sources.list.d/debian.sources)
fi
if [[ -z $mirror && -f /etc/apt/sources.list ]]; then
  mirror=$(awk '$1 == "deb" {print $2; exit}' /etc/apt/sources.list)
fi
[[ -n $mirror ]] || { echo "base-image: no Debian mirror in this host's apt sources" >&2; exit 1; }
command -v debootstrap >/dev/null || { echo "base-image: needs debootstrap (apt-get install debootstrap)" >&2; exit 1; }
root=$(mktemp -d)
trap 'rm -rf "$root"' EXIT
echo "base-image: debootstrap bookworm (minbase, python3, python3-venv) ..." >&2
debootstrap --variant=minbase --include=python3,python3-venv bookworm "$root" "$mirror" >"$root.log" 2>&1 \
  || { tail -5 "$root.log" >&2; rm -f "$root.log"; exit 1; }
rm -f "$root.log"
rm -rf "$root"/var/cache/apt/archives/*.deb "$root"/var/lib/apt/lists/*
tar -C "$root" -c . | docker import -c 'ENV LANG=C.UTF-8' - "$tag" >/dev/null
echo "base-image: $tag" >&2
