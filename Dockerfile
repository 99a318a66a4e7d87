# The images every coopcruise container runs, from the wheels docker/prepare.sh puts in
# wheelhouse/ with the host's pip (no index is reached during the build). BASE is any image
# with Python 3.11 and its venv module. Two targets:
#   node  what docker-compose.yml runs: a node's dependencies and coopcruise
#   dask  what docker-compose.dask.yml runs: those, the cluster extra (Dask) and coopcruise
# The dependencies come first, so that a change to coopcruise's own code rebuilds only the
# last layer of each.
ARG BASE=python:3.11-slim
FROM ${BASE} AS deps
ENV PYTHONUNBUFFERED=1 PYTHONDONTWRITEBYTECODE=1 MPLBACKEND=Agg PATH=/opt/coopcruise/bin:$PATH
COPY wheelhouse/deps /wheelhouse/deps
RUN python3 -m venv /opt/coopcruise \
 && /opt/coopcruise/bin/pip install --quiet --no-index --find-links /wheelhouse/deps /wheelhouse/deps/*.whl \
 && rm -rf /wheelhouse/deps /root/.cache
WORKDIR /work
ENTRYPOINT ["coopcruise"]
CMD ["--help"]

FROM deps AS node
COPY wheelhouse/project /wheelhouse/project
RUN /opt/coopcruise/bin/pip install --quiet --no-index --no-deps /wheelhouse/project/*.whl \
 && rm -rf /wheelhouse /root/.cache

FROM deps AS cluster
COPY wheelhouse/cluster /wheelhouse/cluster
RUN /opt/coopcruise/bin/pip install --quiet --no-index --find-links /wheelhouse/cluster "dask[distributed]" \
 && rm -rf /wheelhouse /root/.cache

FROM cluster AS dask
COPY wheelhouse/project /wheelhouse/project
RUN /opt/coopcruise/bin/pip install --quiet --no-index --no-deps /wheelhouse/project/*.whl \
 && rm -rf /wheelhouse /root/.cache
