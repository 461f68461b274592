# myohand console for a lab PC.
#   docker build -t myohand .
#   docker run --rm -p 8000:8000 -p 8080:8080 -v myohand-data:/data -e MYOHAND_TOKEN=change-me myohand
# A serial hand: add  --device /dev/ttyACM0 -e MYOHAND_HAND=serial:///dev/ttyACM0  (see README).
# The steps below are the same install steps that `make test` runs: `npm ci && npm run build`
# for the page, then `pip install .`, whose wheel carries the built page
# (tests/server/test_wheel.py builds and checks that wheel in a fresh venv).

# --- stage 1: the operator page (uPlot from npm) ---------------------------------------------
FROM node:20-bookworm-slim AS web
WORKDIR /src/web
COPY web/package.json web/package-lock.json web/build.mjs ./
COPY web/src ./src
RUN npm ci --no-audit --no-fund && npm run build

# --- stage 2: slim Python runtime -------------------------------------------------------------
FROM python:3.11-slim-bookworm AS runtime
ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    NUMBA_CACHE_DIR=/tmp/numba-cache \
    MYOHAND_HOST=0.0.0.0 \
    MYOHAND_PORT=8000 \
    MYOHAND_VISER_PORT=8080 \
    MYOHAND_DATA_DIR=/data
WORKDIR /app
COPY pyproject.toml setup.py MANIFEST.in README.md ./
COPY controller ./controller
COPY server ./server
COPY --from=web /src/web/dist ./web/dist
RUN pip install '.[devices]'
RUN useradd --create-home --uid 1000 --groups dialout myohand \
    && mkdir -p /data && chown myohand:myohand /data
USER myohand
VOLUME ["/data"]
EXPOSE 8000 8080
HEALTHCHECK --interval=10s --timeout=3s --start-period=20s --retries=3 \
    CMD python -c "import os, httpx, sys; sys.exit(0 if httpx.get(f'http://127.0.0.1:{os.environ.get(\"MYOHAND_PORT\", \"8000\")}/api/health', timeout=2).status_code == 200 else 1)"
CMD ["myohand", "serve"]
