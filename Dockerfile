# syntax=docker/dockerfile:1.7
#
# pam-control: the live control server with its dashboard, in a container.
#
#   docker build -t pam-control .
#   docker run --rm -p 8000:8000 -e PAM_TOKEN="$(openssl rand -hex 16)" pam-control
#
# then open http://<host>:8000/?token=<the token>. The container binds 0.0.0.0 and therefore
# refuses to start without PAM_TOKEN (the token is read from the environment only, so it never
# shows in `ps`; docker/entrypoint.sh). `hadolint Dockerfile` is clean, and tests/e2e/test_docker.py
# runs each stage's commands outside a container. Runs are kept in the volume /data (PAM_DB).
# Other PAM_* settings (PAM_PLANT, PAM_RIG, PAM_ALLOWED_ORIGINS, ...) pass through `-e` as well.

# ---- stage 1: the dashboard's third-party assets, exactly as web/package-lock.json locks them
FROM node:20-bookworm-slim AS web
SHELL ["/bin/bash", "-o", "pipefail", "-c"]
WORKDIR /src/web
COPY web/package.json web/package-lock.json ./
# The same files and stamp as hatch_build.py makes (VENDOR_FILES, and the lock's SHA-256), so
# the Python stage's build hook finds web/vendor/ current and needs no Node.
RUN npm ci --omit=peer --ignore-scripts --no-audit --no-fund --loglevel=error \
 && mkdir -p vendor \
 && cp node_modules/uplot/dist/uPlot.esm.js node_modules/uplot/dist/uPlot.min.css \
       node_modules/uplot/LICENSE vendor/ \
 && cp node_modules/swagger-ui-dist/swagger-ui-bundle.js node_modules/swagger-ui-dist/swagger-ui.css \
       node_modules/swagger-ui-dist/favicon-32x32.png \
       node_modules/swagger-ui-dist/swagger-ui-bundle.js.LICENSE.txt vendor/ \
 && cp node_modules/swagger-ui-dist/LICENSE vendor/swagger-ui.LICENSE \
 && cp node_modules/swagger-ui-dist/NOTICE vendor/swagger-ui.NOTICE \
 && cp node_modules/redoc/bundles/redoc.standalone.js \
       node_modules/redoc/bundles/redoc.standalone.js.LICENSE.txt vendor/ \
 && cp node_modules/redoc/LICENSE vendor/redoc.LICENSE \
 && sha256sum package-lock.json | cut -d ' ' -f 1 > vendor/.stamp

# ---- stage 2: build the wheel (the hook puts the page into it as server/web/)
FROM python:3.12-slim AS build
ENV PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1
WORKDIR /src
COPY pyproject.toml README.md hatch_build.py ./
COPY pam_control ./pam_control
COPY server ./server
COPY web/index.html web/dashboard.css web/package.json web/package-lock.json ./web/
COPY web/js ./web/js
COPY --from=web /src/web/vendor ./web/vendor
RUN pip wheel --no-deps --wheel-dir /wheels .

# ---- stage 3: slim runtime, non-root
FROM python:3.12-slim
ENV PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PAM_PORT=8000 PAM_DB=/data/runs.sqlite
COPY --from=build /wheels /wheels
# With the `export` extra (pyarrow, mcap): the run exports in Parquet and MCAP work here too
# (without it they answer 501). The glob names the one wheel; the extra follows its path.
RUN pip install "$(echo /wheels/pam_control-*.whl)[export]" && rm -rf /wheels \
 && groupadd --system --gid 10001 pam \
 && useradd --system --uid 10001 --gid pam --home-dir /home/pam --create-home pam \
 && mkdir -p /data && chown pam:pam /data
# docker/entrypoint.sh: refuses to start without PAM_TOKEN, then `pam-control serve`.
COPY --chmod=755 docker/entrypoint.sh /usr/local/bin/pam-entrypoint
USER 10001:10001
WORKDIR /home/pam
VOLUME ["/data"]
EXPOSE 8000
HEALTHCHECK --interval=30s --timeout=3s --start-period=10s \
  CMD ["python", "-c", "import urllib.request,os; urllib.request.urlopen('http://127.0.0.1:%s/healthz' % os.environ.get('PAM_PORT', '8000'), timeout=2)"]
ENTRYPOINT ["/usr/local/bin/pam-entrypoint"]
