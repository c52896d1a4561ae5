#!/bin/sh
# The container's entrypoint (Dockerfile: /usr/local/bin/pam-entrypoint): serve on all interfaces,
# only behind a token taken from the environment (so it never shows in `ps`).
#
#   PAM_TOKEN  required (8+ characters); without it the container refuses to start (exit 2)
#   PAM_PORT   TCP port (the image sets 8000)
#   PAM_HOST   bind address, 0.0.0.0 unless set (the tests bind 127.0.0.1 with the same script)
#
# Further arguments go to `pam-control serve`.
set -eu
host="${PAM_HOST:-0.0.0.0}"
if [ -z "${PAM_TOKEN:-}" ]; then
  echo "pam-control: refusing to serve on ${host} without a token: run with -e PAM_TOKEN=<8+ characters>" >&2
  exit 2
fi
exec pam-control serve --host "${host}" --port "${PAM_PORT:-8000}" "$@"
