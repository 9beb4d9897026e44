# One image for every triax service: docker compose -f deploy/compose.yaml up
FROM python:3.11-slim

ENV PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    NUMBA_CACHE_DIR=/home/triax/.cache/numba

RUN useradd --create-home --uid 1000 triax \
    && mkdir -p /data && chown triax:triax /data

WORKDIR /opt/triax
COPY pyproject.toml README.md ./
COPY triax ./triax
COPY schemas ./schemas
COPY services ./services
COPY deploy ./deploy
RUN pip install ".[peers]"

USER triax
# compile the filters once at build time so that services start quickly
RUN python -c "from triax.services.estimate import VARIANTS, make_filter; \
[make_filter(v, 100.0).update([0, 0, 0], [0, 0, -9.81], [0.2, 0, 0.4]) for v in VARIANTS]"

EXPOSE 7447 8080 8765
CMD ["triax", "--help"]
