#!/usr/bin/env bash
# A fleet split over two network namespaces joined by a veth pair, as on two machines:
# the source, world, channel and recorder in namespace A (10.77.0.1), the AUVs in
# namespace B (10.77.0.2), Zenoh over TCP between them, multicast scouting off. Needs
# unprivileged user namespaces (unshare -Urn) and iproute2; no root.
#
#   tests/netns.sh BIN_DIR OUT_DIR SCENARIO [--set KEY=VALUE ...]
#
# BIN_DIR holds the auvnet-* node binaries; the recorder writes the run to OUT_DIR. Runs
# the default strategy (cnet), seed 1, with the scenario's fleet. Exits non-zero if any
# node fails. tests/launch.rs runs it and compares the result with `auvnet run`.
set -euo pipefail

if [[ "${AUVNET_NETNS_INNER:-}" != 1 ]]; then
    # Become root of a fresh user namespace, in a fresh network namespace (A).
    exec unshare -Urn env AUVNET_NETNS_INNER=1 bash "$0" "$@"
fi

bin=$1 out=$2 scenario=$3
shift 3
ip link set lo up

# Namespace B, held open by a sleeping process.
unshare -n sleep 600 &
holder=$!
pids=()
cleanup() {
    for pid in "${pids[@]}"; do kill "$pid" 2>/dev/null || true; done
    kill "$holder" 2>/dev/null || true
}
trap cleanup EXIT
for _ in $(seq 100); do
    [[ "$(readlink /proc/$holder/ns/net)" != "$(readlink /proc/$$/ns/net)" ]] && break
    sleep 0.02
done

ip link add vA type veth peer name vB netns "$holder"
ip addr add 10.77.0.1/24 dev vA
ip link set vA up
nsenter -t "$holder" -n sh -c 'ip link set lo up; ip addr add 10.77.0.2/24 dev vB; ip link set vB up'

common=(-m peer --no-multicast-scouting --scenario "$scenario" --run "netns-$$" --seed 1
    --strategy cnet --scan-deadline-ms 30000 "$@")
seed=tcp/10.77.0.1:7447
"$bin/auvnet-recorder" -l "$seed" "${common[@]}" --out "$out" &
pids+=($!)
for node in source world channel; do
    "$bin/auvnet-$node" -l tcp/10.77.0.1:0 -e "$seed" "${common[@]}" &
    pids+=($!)
done
auvs=$(grep -c '^\[\[auv\]\]' "$scenario")  # the AUVs the file lists
for ((a = 0; a < auvs; a++)); do
    nsenter -t "$holder" -n "$bin/auvnet-auv" --auv "$a" -l tcp/10.77.0.2:0 -e "$seed" "${common[@]}" &
    pids+=($!)
done

failed=0
for pid in "${pids[@]}"; do
    wait "$pid" || failed=1
done
pids=()
exit $failed
