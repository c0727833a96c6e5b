#!/usr/bin/env bash
# What the test suite needs beyond the virtualenv, installed or started if missing:
# a Redis on 127.0.0.1:6379 (the Redis session and catalog tests talk to a real one) and
# Debian's headless Chromium + chromedriver (the operator page's browser test), and Node.js + npm
# (the third-party Node client in clients/node, whose npm packages tests/clients/test_node_client.py installs), and
# curl and jq (the runnable examples of docs/examples.md).
# Run by `make test`, so a fresh clone needs no other step; idempotent and quick when all is there.
set -euo pipefail

redis_up() { redis-cli -h 127.0.0.1 -p 6379 ping 2>/dev/null | grep -q PONG; }

need=()
command -v redis-server >/dev/null || need+=(redis-server)
command -v chromium >/dev/null || need+=(chromium)
command -v chromedriver >/dev/null || need+=(chromium-driver)
command -v node >/dev/null || need+=(nodejs)
command -v npm >/dev/null || need+=(npm)
command -v curl >/dev/null || need+=(curl)  # docs/examples.md, run by tests/docs/test_docs_examples.py
command -v jq >/dev/null || need+=(jq)
command -v file >/dev/null || need+=(file)
if ((${#need[@]})); then
    echo "installing ${need[*]} (apt-get)"
    sudo_=""; [ "$(id -u)" -eq 0 ] || sudo_="sudo"
    log=$(mktemp)
    if ! { $sudo_ apt-get update -qq && DEBIAN_FRONTEND=noninteractive $sudo_ apt-get install -y -qq \
            --no-install-recommends "${need[@]}"; } >"$log" 2>&1; then
        cat "$log" >&2; echo "apt-get could not install ${need[*]}" >&2; exit 1
    fi
    rm -f "$log"
fi

if ! redis_up; then
    echo "redis is not answering on 127.0.0.1:6379; starting redis-server"
    redis-server --daemonize yes --bind 127.0.0.1 --port 6379 --save "" --appendonly no
    for _ in $(seq 1 50); do redis_up && break; sleep 0.2; done
    redis_up || { echo "redis-server did not come up on 127.0.0.1:6379" >&2; exit 1; }
fi
