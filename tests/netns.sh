#!/usr/bin/env bash
# A fleet split over two network namespaces joined by a veth pair, as on two machines:
# the source, world, channel and recorder in namespace A (10.77.0.1), the AUVs in
# namespace B (10.77.0.2), Zenoh over TCP between them, multicast scouting off. Needs
# unprivileged user namespaces (unshare -Urn) and iproute2; no root.
#
#   tests/netns.sh BIN_DIR OUT_DIR SCENARIO [--modem udp [--slot-ms MS]] [--set KEY=VALUE ...]
#
# With `--modem udp` there is no channel: each AUV has its `auvnet-modem` bridge beside it
# in namespace B (its hull), the bridges carry the reports to each other as UDP datagrams
# (the UDP driver, no modem behind it, on 10.77.0.2:47000+i), and the recorder writes the
# bridges' counts. `--slot-ms` is the bridges' TDMA slot.
#
# BIN_DIR holds the auvnet-* node binaries; the recorder writes the run to OUT_DIR. Runs
# the default strategy (cnet), seed 1, with the scenario's fleet. Exits non-zero if any
# node fails, and 77 (saying why on stderr) where the namespaces cannot be made.
# tests/launch.rs and tests/modem.rs run it and compare the result with `auvnet run`.
set -euo pipefail

if [[ "${AUVNET_NETNS_INNER:-}" != 1 ]]; then
    # Probe first, so that a machine without user namespaces or iproute2 skips, not fails.
    if ! command -v ip >/dev/null || ! command -v nsenter >/dev/null \
        || ! unshare -Urn ip link add probe0 type veth peer name probe1 2>/dev/null; then
        echo "SKIPPED: cannot create a user and network namespace with a veth pair here" \
            "(needs unshare -Urn, nsenter and iproute2's ip)" >&2
        exit 77
    fi
    # Become root of a fresh user namespace, in a fresh network namespace (A).
    exec unshare -Urn env AUVNET_NETNS_INNER=1 bash "$0" "$@"
fi

bin=$1 out=$2 scenario=$3
shift 3
modem="" slot=()
node_args=()
while (($#)); do
    case $1 in
    --modem)
        [[ "${2:-}" == udp ]] || { echo "netns.sh: --modem: only udp (no emulator here)" >&2; exit 2; }
        modem=udp
        shift 2
        ;;
    --slot-ms)
        slot=(--slot-ms "$2")
        shift 2
        ;;
    *)
        node_args+=("$1")
        shift
        ;;
    esac
done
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
    --strategy cnet --scan-deadline-ms 30000 ${node_args[@]+"${node_args[@]}"})
links=(source world channel)
if [[ -n $modem ]]; then
    common+=(--modem)
    links=(source world)
fi
seed=tcp/10.77.0.1:7447
"$bin/auvnet-recorder" -l "$seed" "${common[@]}" --out "$out" &
pids+=($!)
for node in "${links[@]}"; do
    "$bin/auvnet-$node" -l tcp/10.77.0.1:0 -e "$seed" "${common[@]}" &
    pids+=($!)
done
auvs=$(grep -c '^\[\[auv\]\]' "$scenario")  # the AUVs the file lists
for arg in ${node_args[@]+"${node_args[@]}"}; do
    # A fleet.size set on the command line takes the first AUVs of the file.
    [[ $arg == fleet.size=* ]] && auvs=${arg#fleet.size=}
done
for ((a = 0; a < auvs; a++)); do
    nsenter -t "$holder" -n "$bin/auvnet-auv" --auv "$a" -l tcp/10.77.0.2:0 -e "$seed" "${common[@]}" &
    pids+=($!)
    if [[ -n $modem ]]; then
        # AUV a's modem is address a + 1 on 10.77.0.2:47000+a; it sends to every other.
        device="udp:10.77.0.2:$((47000 + a))"
        for ((p = 0; p < auvs; p++)); do
            ((p == a)) || device+=",$((p + 1))=10.77.0.2:$((47000 + p))"
        done
        nsenter -t "$holder" -n "$bin/auvnet-modem" --auv "$a" --protocol udp --device "$device" \
            ${slot[@]+"${slot[@]}"} -l tcp/10.77.0.2:0 -e "$seed" "${common[@]}" &
        pids+=($!)
    fi
done

failed=0
for pid in "${pids[@]}"; do
    wait "$pid" || failed=1
done
pids=()
exit $failed
