#!/usr/bin/env bash
# Runs a command and prints its peak anonymous resident memory (RssAnon, the heap and
# buffers; unlike `time -v`'s max RSS it leaves out the binary's file pages), sampled every
# 20 ms from /proc. Usage: tools/peak_rss_anon.sh COMMAND [ARGS...]
set -euo pipefail
"$@" &
pid=$!
peak=0
while kill -0 "$pid" 2>/dev/null; do
    kb=$(awk '/^RssAnon:/ {print $2}' "/proc/$pid/status" 2>/dev/null || echo 0)
    [ -n "$kb" ] && [ "$kb" -gt "$peak" ] && peak=$kb
    sleep 0.02
done
wait "$pid"
rc=$?
echo "peak RssAnon: $((peak / 1024)) MiB ($peak kB)" >&2
exit $rc
