#!/usr/bin/env bash
# Second half of loopback_ns.sh, run inside the fresh network namespace: bring lo up, make sure
# nothing but lo exists, then run the command.
set -euo pipefail
if command -v ip >/dev/null 2>&1; then ip link set lo up; else ifconfig lo up; fi
# /proc/net/dev lists the interfaces of this process's network namespace (/sys may show the host's).
others=$(awk -F: 'NR > 2 { gsub(/ /, "", $1); if ($1 != "lo") print $1 }' /proc/net/dev)
if [ -n "$others" ]; then
  echo "loopback_ns: unexpected interfaces in the namespace: $others" >&2
  exit 97
fi
export DEEP_SPEED_INS_NETNS=1
exec "$@"
