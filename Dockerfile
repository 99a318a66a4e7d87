# The one image every coopcruise container runs (see docker-compose.yml). Built from the
# wheels `./dev compose` puts in wheelhouse/ with the host's pip: no index is reached
# during the build. BASE is any image with Python 3.11 and its venv module.
ARG BASE=python:3.11-slim
FROM ${BASE}
ENV PYTHONUNBUFFERED=1 PYTHONDONTWRITEBYTECODE=1 MPLBACKEND=Agg PATH=/opt/coopcruise/bin:$PATH
# the dependencies first: a change to coopcruise's own code rebuilds only the last layers
COPY wheelhouse/deps /wheelhouse/deps
RUN python3 -m venv /opt/coopcruise \
 && /opt/coopcruise/bin/pip install --quiet --no-index --find-links /wheelhouse/deps /wheelhouse/deps/*.whl \
 && rm -rf /wheelhouse/deps /root/.cache
COPY wheelhouse/project /wheelhouse/project
RUN /opt/coopcruise/bin/pip install --quiet --no-index --no-deps /wheelhouse/project/*.whl \
 && rm -rf /wheelhouse /root/.cache
WORKDIR /work
ENTRYPOINT ["coopcruise"]
CMD ["--help"]
