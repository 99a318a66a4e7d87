# The Dask workers' image (docker-compose.dask.yml): the node image and the cluster extra,
# from the wheels docker/prepare.sh puts in wheelhouse/cluster (no index is reached).
ARG NODE=coopcruise-node:latest
FROM ${NODE}
COPY wheelhouse/cluster /wheelhouse/cluster
RUN /opt/coopcruise/bin/pip install --quiet --no-index --find-links /wheelhouse/cluster "dask[distributed]" \
 && rm -rf /wheelhouse /root/.cache
