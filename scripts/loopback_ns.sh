#!/usr/bin/env bash
# Run a command inside a private network namespace in which only `lo` exists and is up, so that
# DDS (Fast DDS binds every interface, even in LOCALHOST mode) never sees a real network.
#
#   scripts/loopback_ns.sh CMD [ARGS...]
#
# Sets ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST and a random ROS_DOMAIN_ID per run, and
# DEEP_SPEED_INS_NETNS=1 inside the namespace. Root uses `unshare -n`, others `unshare -rn`.
# When no namespace can be made the command still runs, with DEEP_SPEED_INS_NETNS=0 and a loud
# warning: the test suite then skips every DDS test (and fails under CI=true), and the demo falls
# back to offline replay.
set -euo pipefail

if [ "${DEEP_SPEED_INS_NETNS:-}" = 1 ]; then
  exec "$@"
fi

here=$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)
export ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST
# Domain ids 1..100 keep every port in Fast DDS's valid range on Linux.
export ROS_DOMAIN_ID=$(( (RANDOM % 100) + 1 ))
# Nothing of the caller's ROS set-up may widen discovery inside the namespace.
unset ROS_STATIC_PEERS ROS_LOCALHOST_ONLY FASTRTPS_DEFAULT_PROFILES_FILE FASTDDS_DEFAULT_PROFILES_FILE || true

if [ "$(id -u)" = 0 ] && unshare -n true 2>/dev/null; then
  exec unshare -n bash "$here/_in_loopback_ns.sh" "$@"
elif unshare -rn true 2>/dev/null; then
  exec unshare -rn bash "$here/_in_loopback_ns.sh" "$@"
fi

echo "############################################################################" >&2
echo "# loopback_ns: NO PRIVATE NETWORK NAMESPACE could be created (unshare -n/-rn)" >&2
echo "# DDS tests will be SKIPPED; nothing will start rclpy on this network.       " >&2
echo "############################################################################" >&2
export DEEP_SPEED_INS_NETNS=0
exec "$@"
