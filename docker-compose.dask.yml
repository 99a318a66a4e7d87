# A Dask cluster for `coopcruise sweep`: a scheduler and two workers, from the node image
# and the cluster extra (coopcruise-dask; `docker/prepare.sh .venv/bin/python --dask` builds it).
# Then, on the host:
#
#   docker-compose -f docker-compose.dask.yml up -d
#   .venv/bin/coopcruise sweep paper-emu-nonsymmetric --set network.v2v.delay_ms=0:200:50 \
#       --scheduler tcp://localhost:8786 --out runs/sweep
#   docker-compose -f docker-compose.dask.yml down
#
# The workers get every point's scenario in full from the sweep (no scenario file is needed
# in a container) and send each run's metrics and MCAP log back to the sweep, which writes
# them into --out. Results go through the scheduler, so only its port (8786) needs to reach
# the host; 8787 is its dashboard. A worker runs one point at a time (--nthreads 1: a run is
# one busy Python thread); another worker is another service like these two.
# The host's dask and distributed should be the versions in the image (both come from the
# project's cluster extra).

version: "2.4"

x-dask: &dask
  image: coopcruise-dask:${COOPCRUISE_IMAGE_TAG:-latest}
  init: true
  working_dir: /work
  entrypoint: [dask]
  volumes: ["./examples:/work/examples:ro"]  # controller plug-ins, at the path a scenario names on the host

services:
  scheduler:
    <<: *dask
    command: [scheduler, --host, 0.0.0.0, --port, "8786", --dashboard-address, ":8787"]
    ports: ["8786:8786", "8787:8787"]

  worker-1:
    <<: *dask
    command: [worker, "tcp://scheduler:8786", --name, worker-1, --nthreads, "1", --local-directory, /tmp,
              --no-dashboard]
    depends_on: [scheduler]

  worker-2:
    <<: *dask
    command: [worker, "tcp://scheduler:8786", --name, worker-2, --nthreads, "1", --local-directory, /tmp,
              --no-dashboard]
    depends_on: [scheduler]
