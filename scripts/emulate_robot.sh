#!/usr/bin/env bash
# Emulate a robot-class computer and its WiFi link on this machine (root, cgroup v1).
#
#   scripts/emulate_robot.sh up [--budget 0.25] [--rate 30mbit] [--delay 3ms] [--jitter 1ms]
#                               [--loss 0.1%] [--subnet 10.77.0.0/24] [--prefix cvs]
#                               [--shaper auto|netem|nfqueue]
#   scripts/emulate_robot.sh run [--prefix cvs] robot|camera|cloud -- CMD [ARG...]
#   scripts/emulate_robot.sh status [--prefix cvs]        # JSON on stdout
#   scripts/emulate_robot.sh down [--prefix cvs]
#
# `up` creates (idempotently; a second `up` applies new settings):
#   - the CPU budget: cgroup `cloudvslam-robot` (`cloudvslam-robot-<prefix>` for another
#     prefix) in the cpu and cpuacct hierarchies, cfs period 100000 us, quota = budget x period
#     (budget is a share of ONE core; 1.5 means one and a half cores);
#   - the link: network namespaces <prefix>-robot and <prefix>-cloud joined by a veth pair,
#     `to-cloud` (robot end, 10.77.0.2) and `to-robot` (cloud end, 10.77.0.1), no default
#     route (no DNS: use addresses), IPv6 off on the veth. Both directions are shaped
#     alike: with `tc netem rate R delay D J loss L` on each end's egress when the kernel has
#     sch_netem; otherwise (`--shaper nfqueue`, chosen automatically) with `tc tbf rate R` on
#     each end's egress and, on each end's ingress, an iptables rule dropping a random share L
#     and a delay daemon (`python -m cloudvslam.emulation delay`, SCHED_FIFO 1, not in the
#     cgroup) holding each packet D +- J (uniform) on an NFQUEUE, in order. (On the receiving
#     side, because packets held on the sender would count against its TCP small queues.)
# Nothing changes in the root network namespace. Settings go to /run/<cgroup>.env.
#
# `run robot` executes CMD in the robot namespace and the cpu cgroup (children inherit it);
# `run camera` in the robot namespace but outside the cgroup (a camera driver is not charged to
# the robot's CPU); `run cloud` in the cloud namespace. The environment, the working directory
# and every mount pass through (nsenter --net: files, /tmp, /dev/shm and Unix sockets are
# shared, only the network is apart; /sys/class/net lists the root namespace's devices), and
# the exit code is CMD's. A robot program reaches a cloud server at 10.77.0.1, which must
# listen there or on 0.0.0.0 inside the cloud namespace; 127.0.0.1 is each namespace's own
# loopback, and nothing in the root namespace is reachable from either.
#
# `down` stops every process left in the cgroup or the namespaces (SIGTERM, then SIGKILL),
# removes the cgroup and both namespaces (and so the veth), and the state file.
#
# Exit codes: 0 ok, 1 error (not root, no cgroup v1, not up, a failing tool), 2 usage.
# CLOUDVSLAM_CGROUP_ROOT (default /sys/fs/cgroup) locates the v1 hierarchies; CLOUDVSLAM_PYTHON
# the Python that runs the delay daemon (default: the repository's .venv, else python3).
set -euo pipefail

readonly PROGRAM=emulate_robot.sh
REPOSITORY=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
readonly REPOSITORY
readonly CGROUP_ROOT=${CLOUDVSLAM_CGROUP_ROOT:-/sys/fs/cgroup}
readonly RUN_DIR=/run
readonly PERIOD_US=100000
readonly ROBOT_DEVICE=to-cloud
readonly CLOUD_DEVICE=to-robot
readonly LOSS_RULE=cloudvslam-loss
readonly DELAY_RULE=cloudvslam-delay
readonly NFQUEUE_NUMBER=0
readonly TBF_BURST=15kb    # ten full frames: a WiFi aggregate
readonly TBF_LATENCY=100ms # queueing before tail drop, like a WiFi driver's buffer
readonly NETEM_LIMIT=1000  # packets (netem's default)

# The defaults; src/cloudvslam/emulation.py's EmulationSettings has the same values.
budget=0.25
rate=30mbit
delay=3ms
jitter=1ms
loss=0.1%
subnet=10.77.0.0/24
prefix=cvs
shaper=auto

usage_line() {
  echo "usage: $PROGRAM up [--budget B] [--rate R] [--delay D] [--jitter J] [--loss L%]" \
    "[--subnet A.B.C.D/N] [--prefix P] [--shaper auto|netem|nfqueue]" \
    "| run [--prefix P] robot|camera|cloud -- CMD... | status [--prefix P]" \
    "| down [--prefix P] | --help"
}

usage() {
  usage_line
  cat <<'EOF'

Emulates a robot-class computer (a CPU budget in a cgroup v1) and its WiFi link (two network
namespaces joined by a shaped veth pair) on this machine. Needs root.

  up       create or update the emulation
             --budget B   CPU share of ONE core for the robot (0.25; > 1 allowed)
             --rate R     link rate each way, tc units (30mbit)
             --delay D    one-way delay (3ms); the RTT is about 2 x D
             --jitter J   one-way delay jitter, uniform +-J (1ms)
             --loss L%    random loss each way (0.1%)
             --subnet S   the link's /N; cloud end .1, robot end .2 (10.77.0.0/24)
             --prefix P   names: P-robot, P-cloud, cgroup cloudvslam-robot[-P] (cvs)
             --shaper X   netem, nfqueue (tbf + iptables + delay daemon) or auto (auto)
  run      run CMD as the robot (robot namespace + cgroup), the camera (robot namespace,
           no cgroup) or the cloud (cloud namespace); returns CMD's exit code
  status   JSON: budget, cgroup usage and throttling, link settings, counters each way
  down     stop what is left in the emulation and remove it (safe when nothing is up)

A robot program reaches the cloud at 10.77.0.1 (the server listens there or on 0.0.0.0 in
the cloud namespace); 127.0.0.1 is each namespace's own. Files, /tmp, /dev/shm and Unix
sockets are shared by all three roles: only the network is apart.

Example:
  scripts/emulate_robot.sh up --budget 0.25
  scripts/emulate_robot.sh run cloud -- python3 -m http.server --bind 10.77.0.1 8000 &
  scripts/emulate_robot.sh run robot -- python3 -c \
    'import urllib.request as r; print(len(r.urlopen("http://10.77.0.1:8000/").read()))'
  scripts/emulate_robot.sh status
  scripts/emulate_robot.sh down      # also stops the server
EOF
}

die() {
  echo "$PROGRAM: $*" >&2
  exit 1
}

usage_error() {
  echo "$PROGRAM: $*" >&2
  usage_line >&2
  exit 2
}

# --- settings --------------------------------------------------------------------------------

derive_names() {
  robot_ns=$prefix-robot
  cloud_ns=$prefix-cloud
  if [ "$prefix" = cvs ]; then
    cgroup=cloudvslam-robot
  else
    cgroup=cloudvslam-robot-$prefix
  fi
  cpu_dir=$CGROUP_ROOT/cpu/$cgroup
  cpuacct_dir=$CGROUP_ROOT/cpuacct/$cgroup
  state_file=$RUN_DIR/$cgroup.env
}

# Microseconds from a tc time (3ms, 500us, 1.5s).
to_microseconds() {
  awk -v value="$1" 'BEGIN {
    number = value; sub(/[a-z]+$/, "", number); unit = substr(value, length(number) + 1)
    scale = (unit == "s") ? 1000000 : (unit == "ms") ? 1000 : 1
    printf "%d\n", number * scale + 0.5
  }'
}

dotted_to_integer() {
  local IFS=.
  # shellcheck disable=SC2086 # split on the dots on purpose
  set -- $1
  echo $(((($1 * 256 + $2) * 256 + $3) * 256 + $4))
}

integer_to_dotted() {
  echo "$((($1 >> 24) & 255)).$((($1 >> 16) & 255)).$((($1 >> 8) & 255)).$(($1 & 255))"
}

validate_settings() {
  local number='[0-9]+([.][0-9]+)?'
  [[ $budget =~ ^$number$ ]] || usage_error "--budget must be a number of cores, not '$budget'"
  budget=$(awk -v b="$budget" 'BEGIN { printf "%g\n", b }')
  quota_us=$(awk -v b="$budget" -v p="$PERIOD_US" 'BEGIN { printf "%d\n", b * p + 0.5 }')
  [ "$quota_us" -ge 1000 ] || usage_error "--budget $budget is below the kernel's 1 ms quota"
  [[ ${rate,,} =~ ^${number}(bit|kbit|mbit|gbit|tbit|bps|kbps|mbps|gbps|tbps)$ ]] ||
    usage_error "--rate must look like 30mbit, not '$rate'"
  [[ $delay =~ ^${number}(us|ms|s)$ ]] || usage_error "--delay must look like 3ms, not '$delay'"
  [[ $jitter =~ ^${number}(us|ms|s)$ ]] || usage_error "--jitter must look like 1ms, not '$jitter'"
  [[ $loss =~ ^${number}%$ ]] || usage_error "--loss must look like 0.1%, not '$loss'"
  awk -v l="${loss%\%}" 'BEGIN { exit !(l <= 100) }' || usage_error "--loss above 100%"
  [[ $shaper =~ ^(auto|netem|nfqueue)$ ]] || usage_error "--shaper must be auto, netem or nfqueue"
  [[ $subnet =~ ^([0-9]{1,3}[.]){3}[0-9]{1,3}/([0-9]{1,2})$ ]] ||
    usage_error "--subnet must look like 10.77.0.0/24, not '$subnet'"
  prefix_length=${subnet#*/}
  if [ "$prefix_length" -lt 8 ] || [ "$prefix_length" -gt 30 ]; then
    usage_error "--subnet needs a prefix length from 8 to 30"
  fi
  local octet address=${subnet%/*}
  for octet in ${address//./ }; do
    [ "$octet" -le 255 ] || usage_error "--subnet $subnet is not an IPv4 address"
  done
  local network mask
  mask=$(((0xffffffff << (32 - prefix_length)) & 0xffffffff))
  network=$(($(dotted_to_integer "${subnet%/*}") & mask))
  cloud_address=$(integer_to_dotted $((network + 1)))
  robot_address=$(integer_to_dotted $((network + 2)))
  delay_us=$(to_microseconds "$delay")
  jitter_us=$(to_microseconds "$jitter")
  [ "$jitter_us" -le "$delay_us" ] || usage_error "--jitter $jitter is larger than --delay $delay"
}

validate_prefix() {
  [[ $prefix =~ ^[a-z0-9][a-z0-9-]{0,39}$ ]] ||
    usage_error "--prefix must be lowercase letters, digits and dashes, not '$prefix'"
}

write_state() {
  local temporary=$state_file.tmp
  {
    echo "PREFIX=$prefix"
    echo "BUDGET=$budget"
    echo "PERIOD_US=$PERIOD_US"
    echo "QUOTA_US=$quota_us"
    echo "RATE=$rate"
    echo "DELAY=$delay"
    echo "JITTER=$jitter"
    echo "LOSS=$loss"
    echo "SUBNET=$subnet"
    echo "SHAPER=$shaper"
    echo "ROBOT_ADDRESS=$robot_address"
    echo "CLOUD_ADDRESS=$cloud_address"
  } >"$temporary"
  mv "$temporary" "$state_file"
}

# Reads the state file written by `up` (plain KEY=value lines, never sourced).
read_state() {
  [ -f "$state_file" ] ||
    die "no emulation '$prefix' is up ($state_file missing); run: $PROGRAM up --prefix $prefix"
  local key value
  while IFS='=' read -r key value; do
    case $key in
      BUDGET) budget=$value ;;
      QUOTA_US) quota_us=$value ;;
      RATE) rate=$value ;;
      DELAY) delay=$value ;;
      JITTER) jitter=$value ;;
      LOSS) loss=$value ;;
      SUBNET) subnet=$value ;;
      SHAPER) shaper=$value ;;
      ROBOT_ADDRESS) robot_address=$value ;;
      CLOUD_ADDRESS) cloud_address=$value ;;
    esac
  done <"$state_file"
}

# --- checks ----------------------------------------------------------------------------------

require_system() {
  [ "$(id -u)" -eq 0 ] || die "must run as root (uid $(id -u)); try: sudo $0 $command"
  if [ ! -f "$CGROUP_ROOT/cpu/cpu.cfs_quota_us" ] ||
    [ ! -f "$CGROUP_ROOT/cpuacct/cpuacct.usage" ]; then
    die "cgroup v1 cpu and cpuacct hierarchies not found under $CGROUP_ROOT" \
      "(no cpu/cpu.cfs_quota_us or cpuacct/cpuacct.usage)"
  fi
  if ! command -v ip >/dev/null || ! ip netns list >/dev/null 2>&1; then
    die "'ip netns' (iproute2) is not available"
  fi
  command -v nsenter >/dev/null || die "nsenter (util-linux) is not installed"
}

# A process that has not exited (an exited one may wait, a zombie, for pid 1 to reap it).
running() {
  local state
  state=$(awk '{ sub(/.*\) /, ""); print $1 }' "/proc/$1/stat" 2>/dev/null) || return 1
  [ -n "$state" ] && [ "$state" != Z ] && [ "$state" != X ]
}

namespace_exists() {
  [ -e "/run/netns/$1" ]
}

# --- up --------------------------------------------------------------------------------------

create_cgroup() {
  mkdir -p "$cpu_dir" "$cpuacct_dir"
  echo "$PERIOD_US" >"$cpu_dir/cpu.cfs_period_us"
  echo "$quota_us" >"$cpu_dir/cpu.cfs_quota_us"
}

# Runs a shell snippet inside a namespace (sysfs and /proc/net as the namespace sees them).
in_namespace() {
  local namespace=$1
  shift
  ip netns exec "$namespace" sh -c "$@"
}

create_link() {
  namespace_exists "$robot_ns" || ip netns add "$robot_ns"
  namespace_exists "$cloud_ns" || ip netns add "$cloud_ns"
  if ! ip -n "$robot_ns" link show "$ROBOT_DEVICE" >/dev/null 2>&1; then
    # Created inside the robot namespace with its peer in the cloud one: the root namespace
    # never sees either end.
    ip -n "$robot_ns" link add "$ROBOT_DEVICE" type veth peer name "$CLOUD_DEVICE" netns "$cloud_ns"
  fi
  local namespace device address
  for namespace in "$robot_ns" "$cloud_ns"; do
    if [ "$namespace" = "$robot_ns" ]; then
      device=$ROBOT_DEVICE address=$robot_address
    else
      device=$CLOUD_DEVICE address=$cloud_address
    fi
    in_namespace "$namespace" \
      "f=/proc/sys/net/ipv6/conf/$device/disable_ipv6; [ ! -e \$f ] || echo 1 >\$f"
    ip -n "$namespace" link set lo up
    ip -n "$namespace" addr flush dev "$device"
    ip -n "$namespace" addr add "$address/$prefix_length" dev "$device"
    ip -n "$namespace" link set "$device" up
    # No default route: DNS and every address beyond the link fail at once (ENETUNREACH)
    # instead of timing out, which a reverse lookup at start-up would (http.server, ...).
    ip -n "$namespace" route del default 2>/dev/null || true
  done
}

netem_arguments() {
  local arguments=(netem limit "$NETEM_LIMIT" delay "$delay")
  [ "$jitter_us" -eq 0 ] || arguments+=("$jitter")
  arguments+=(loss "$loss" rate "$rate")
  echo "${arguments[@]}"
}

delayer_pid_file() {
  echo "$RUN_DIR/$cgroup.$1-delay.pid"
}

stop_delayer() {
  local pid_file pid
  pid_file=$(delayer_pid_file "$1")
  [ -f "$pid_file" ] || return 0
  pid=$(cat "$pid_file")
  if running "$pid"; then
    kill -TERM "$pid" 2>/dev/null || true
    local tries=0
    while running "$pid" && [ "$tries" -lt 50 ]; do
      sleep 0.1
      tries=$((tries + 1))
    done
    kill -KILL "$pid" 2>/dev/null || true
  fi
  rm -f "$pid_file"
}

start_delayer() {
  local role=$1 namespace=$2 pid_file python log
  pid_file=$(delayer_pid_file "$role")
  log=$RUN_DIR/$cgroup.$role-delay.log
  python=${CLOUDVSLAM_PYTHON:-$REPOSITORY/.venv/bin/python}
  [ -x "$python" ] || python=$(command -v python3) || die "no Python for the delay daemon"
  rm -f "$pid_file"
  PYTHONPATH="$REPOSITORY/src${PYTHONPATH:+:$PYTHONPATH}" \
    ip netns exec "$namespace" setsid "$python" -m cloudvslam.emulation delay \
    --queue "$NFQUEUE_NUMBER" --delay-us "$delay_us" --jitter-us "$jitter_us" \
    --pid-file "$pid_file" --realtime </dev/null >"$log" 2>&1 &
  local daemon=$! tries=0
  # The daemon writes its pid file once it holds the queue.
  while [ ! -s "$pid_file" ]; do
    if ! running "$daemon" || [ "$tries" -ge 100 ]; then
      die "the delay daemon in $namespace did not start: $(tail -n 1 "$log" 2>/dev/null)"
    fi
    sleep 0.1
    tries=$((tries + 1))
  done
}

# tbf on the egress for the rate; on the ingress an iptables rule for the loss and NFQUEUE to
# the delay daemon for delay+jitter. On the ingress, since crossing the veth into another
# namespace frees a packet from its socket: held on the sender, it would still count against
# TCP small queues and cap TCP far below the rate (netem orphans its packets for this reason).
# iptables, not nft: kernels without netem often lack nft's queue expression as well.
shape_with_nfqueue() {
  local namespace=$1 device=$2 role=$3
  command -v iptables >/dev/null ||
    die "the kernel has no sch_netem, and the fallback needs iptables (apt-get install iptables)"
  tc -n "$namespace" qdisc replace dev "$device" root tbf rate "$rate" burst "$TBF_BURST" \
    latency "$TBF_LATENCY"
  # The namespace is ours alone: its mangle PREROUTING chain holds only these rules.
  ip netns exec "$namespace" iptables -t mangle -F PREROUTING
  stop_delayer "$role"
  local probability
  probability=$(awk -v l="${loss%\%}" 'BEGIN { print l / 100 }')
  if [ "$probability" != 0 ]; then
    ip netns exec "$namespace" iptables -t mangle -A PREROUTING -i "$device" \
      -m statistic --mode random --probability "$probability" \
      -m comment --comment "$LOSS_RULE" -j DROP
  fi
  if [ "$delay_us" -gt 0 ]; then
    start_delayer "$role" "$namespace"
    ip netns exec "$namespace" iptables -t mangle -A PREROUTING -i "$device" \
      -m comment --comment "$DELAY_RULE" -j NFQUEUE --queue-num "$NFQUEUE_NUMBER"
  fi
}

remove_nfqueue_shaping() {
  local namespace=$1 role=$2
  if command -v iptables >/dev/null; then
    ip netns exec "$namespace" iptables -t mangle -F PREROUTING 2>/dev/null || true
  fi
  stop_delayer "$role"
}

shape_link() {
  local error
  if [ "$shaper" != nfqueue ]; then
    # shellcheck disable=SC2046 # netem_arguments prints separate words
    if error=$(tc -n "$robot_ns" qdisc replace dev "$ROBOT_DEVICE" root \
      $(netem_arguments) 2>&1); then
      shaper=netem
    elif [ "$shaper" = netem ] || [[ $error != *"qdisc kind is unknown"* ]]; then
      die "tc netem failed: $error"
    else
      shaper=nfqueue
    fi
  fi
  if [ "$shaper" = netem ]; then
    remove_nfqueue_shaping "$robot_ns" robot
    remove_nfqueue_shaping "$cloud_ns" cloud
    # shellcheck disable=SC2046
    tc -n "$cloud_ns" qdisc replace dev "$CLOUD_DEVICE" root $(netem_arguments)
  else
    shape_with_nfqueue "$robot_ns" "$ROBOT_DEVICE" robot
    shape_with_nfqueue "$cloud_ns" "$CLOUD_DEVICE" cloud
  fi
}

command_up() {
  # A failed `up` leaves nothing behind.
  trap 'if [ $? -ne 0 ]; then teardown >/dev/null 2>&1 || true; fi' EXIT
  create_cgroup
  create_link
  shape_link
  write_state
  trap - EXIT
  echo "$PROGRAM: up: robot $robot_ns $robot_address (cgroup $cgroup, $budget core)," \
    "cloud $cloud_ns $cloud_address, link $rate $delay +-$jitter loss $loss ($shaper)"
}

# --- run -------------------------------------------------------------------------------------

in_robot_cgroup() {
  grep -q ":cpu:/$cgroup\$\|:cpu,cpuacct:/$cgroup\$\|:cpuacct,cpu:/$cgroup\$" /proc/$$/cgroup
}

# Execs CMD in a network namespace, keeping the pid and every mount: unlike `ip netns exec`,
# nsenter remounts no /sys, so /sys/fs/cgroup stays visible (and /sys/class/net shows the root
# namespace's devices; /proc/net and every socket are the namespace's).
enter() {
  local namespace=$1
  shift
  exec nsenter --net="/run/netns/$namespace" -- "$@"
}

command_run() {
  local role=$1
  shift
  read_state
  if ! namespace_exists "$robot_ns" || ! namespace_exists "$cloud_ns" || [ ! -d "$cpu_dir" ]; then
    die "emulation '$prefix' is only partly up; run: $PROGRAM up --prefix $prefix"
  fi
  case $role in
    robot)
      # This shell's pid, then exec: CMD and all its children are charged to the budget.
      echo $$ >"$cpu_dir/cgroup.procs"
      echo $$ >"$cpuacct_dir/cgroup.procs"
      enter "$robot_ns" "$@"
      ;;
    camera | cloud)
      # Started from inside the robot (its cgroup is inherited): move out of the budget.
      if in_robot_cgroup; then
        echo $$ >"$CGROUP_ROOT/cpu/cgroup.procs"
        echo $$ >"$CGROUP_ROOT/cpuacct/cgroup.procs"
      fi
      if [ "$role" = camera ]; then
        enter "$robot_ns" "$@"
      fi
      enter "$cloud_ns" "$@"
      ;;
  esac
}

# --- status ----------------------------------------------------------------------------------

json_string() {
  local value=${1//\\/\\\\}
  value=${value//\"/\\\"}
  printf '"%s"' "$value"
}

read_number() {
  local value
  value=$(cat "$1" 2>/dev/null) || value=
  echo "${value:-0}"
}

cpu_stat_field() {
  awk -v key="$1" '$1 == key { print $2; found = 1 } END { if (!found) print 0 }' \
    "$cpu_dir/cpu.stat" 2>/dev/null || echo 0
}

# "tx_bytes tx_packets rx_bytes rx_packets" of a veth end, read inside its namespace.
device_counters() {
  in_namespace "$1" \
    "cd /sys/class/net/$2/statistics && echo \$(cat tx_bytes tx_packets rx_bytes rx_packets)" \
    2>/dev/null ||
    echo 0 0 0 0
}

qdisc_line() {
  tc -n "$1" qdisc show dev "$2" root 2>/dev/null | head -n 1 | sed 's/[[:space:]]*$//'
}

qdisc_drops() {
  tc -n "$1" -s qdisc show dev "$2" root 2>/dev/null |
    awk '/dropped/ { sub(/,/, "", $7); print $7; exit }' | grep . || echo 0
}

# Packets the iptables loss rule dropped (the nfqueue shaper; netem counts them in its drops).
loss_drops() {
  if [ "$shaper" != nfqueue ] || ! command -v iptables >/dev/null; then
    echo 0
    return
  fi
  ip netns exec "$1" iptables -t mangle -L PREROUTING -v -n -x 2>/dev/null |
    awk -v rule="/* $LOSS_RULE */" 'index($0, rule) { print $1; exit }' | grep . || echo 0
}

# Packets that went through the delay queue (nfnetlink_queue's id_sequence).
delayed_packets() {
  in_namespace "$1" "cat /proc/net/netfilter/nfnetlink_queue" 2>/dev/null |
    awk -v q="$NFQUEUE_NUMBER" '$1 == q { print $8 }' | grep . || echo 0
}

delayer_pid_json() {
  local pid_file pid
  pid_file=$(delayer_pid_file "$1")
  pid=$(cat "$pid_file" 2>/dev/null) || pid=
  if [ -n "$pid" ] && running "$pid"; then echo "$pid"; else echo null; fi
}

end_json() {
  local namespace=$1 device=$2 address=$3 role=$4
  printf '{"namespace": %s, "device": %s, "address": %s, ' \
    "$(json_string "$namespace")" "$(json_string "$device")" "$(json_string "$address")"
  printf '"mtu": %s, "qdisc": %s, "delayer_pid": %s}' \
    "$(in_namespace "$namespace" "cat /sys/class/net/$device/mtu" 2>/dev/null || echo 0)" \
    "$(json_string "$(qdisc_line "$namespace" "$device")")" "$(delayer_pid_json "$role")"
}

# One direction: what the sending end transmitted and the receiving end got, and the drops.
direction_json() {
  local sender_ns=$1 sender_device=$2 receiver_ns=$3 receiver_device=$4 sent received
  read -r -a sent <<<"$(device_counters "$sender_ns" "$sender_device")"
  read -r -a received <<<"$(device_counters "$receiver_ns" "$receiver_device")"
  printf '{"bytes": %s, "packets": %s, "received_bytes": %s, "received_packets": %s, ' \
    "${sent[0]}" "${sent[1]}" "${received[2]}" "${received[3]}"
  printf '"qdisc_drops": %s, "loss_drops": %s, "delayed_packets": %s}' \
    "$(qdisc_drops "$sender_ns" "$sender_device")" "$(loss_drops "$receiver_ns")" \
    "$(delayed_packets "$receiver_ns")"
}

command_status() {
  local namespaces=false cgroup_present=false
  namespace_exists "$robot_ns" && namespace_exists "$cloud_ns" && namespaces=true
  [ -d "$cpu_dir" ] && [ -d "$cpuacct_dir" ] && cgroup_present=true
  if [ ! -f "$state_file" ] || [ "$namespaces" = false ] || [ "$cgroup_present" = false ]; then
    printf '{"up": false, "prefix": %s, "state_file": %s, "namespaces": %s, "cgroup": %s}\n' \
      "$(json_string "$prefix")" "$(json_string "$state_file")" "$namespaces" "$cgroup_present"
    return
  fi
  read_state
  local pids
  pids=$(sort -n "$cpu_dir/cgroup.procs" | paste -sd, -)
  printf '{"up": true, "prefix": %s, "state_file": %s,\n' \
    "$(json_string "$prefix")" "$(json_string "$state_file")"
  printf ' "cpu": {"budget": %s, "cgroup": %s, "cpu_path": %s, "cpuacct_path": %s, ' \
    "$budget" "$(json_string "$cgroup")" "$(json_string "$cpu_dir")" \
    "$(json_string "$cpuacct_dir")"
  printf '"period_us": %s, "quota_us": %s, "usage_ns": %s, "nr_periods": %s, ' \
    "$(read_number "$cpu_dir/cpu.cfs_period_us")" "$(read_number "$cpu_dir/cpu.cfs_quota_us")" \
    "$(read_number "$cpuacct_dir/cpuacct.usage")" "$(cpu_stat_field nr_periods)"
  printf '"nr_throttled": %s, "throttled_time_ns": %s, "pids": [%s]},\n' \
    "$(cpu_stat_field nr_throttled)" "$(cpu_stat_field throttled_time)" "$pids"
  printf ' "link": {"shaper": %s, "rate": %s, "delay": %s, "jitter": %s, "loss": %s, ' \
    "$(json_string "$shaper")" "$(json_string "$rate")" "$(json_string "$delay")" \
    "$(json_string "$jitter")" "$(json_string "$loss")"
  printf '"subnet": %s},\n' "$(json_string "$subnet")"
  printf ' "robot": %s,\n' "$(end_json "$robot_ns" "$ROBOT_DEVICE" "$robot_address" robot)"
  printf ' "cloud": %s,\n' "$(end_json "$cloud_ns" "$CLOUD_DEVICE" "$cloud_address" cloud)"
  printf ' "robot_to_cloud": %s,\n' \
    "$(direction_json "$robot_ns" "$ROBOT_DEVICE" "$cloud_ns" "$CLOUD_DEVICE")"
  printf ' "cloud_to_robot": %s}\n' \
    "$(direction_json "$cloud_ns" "$CLOUD_DEVICE" "$robot_ns" "$ROBOT_DEVICE")"
}

# --- down ------------------------------------------------------------------------------------

emulation_pids() {
  {
    cat "$cpu_dir/cgroup.procs" "$cpuacct_dir/cgroup.procs" 2>/dev/null || true
    local namespace
    for namespace in "$robot_ns" "$cloud_ns"; do
      if namespace_exists "$namespace"; then ip netns pids "$namespace" 2>/dev/null || true; fi
    done
  } | grep -vx "$$" | sort -un || true
}

stop_processes() {
  local pids tries=0
  pids=$(emulation_pids)
  [ -n "$pids" ] || return 0
  # shellcheck disable=SC2086 # one pid a word
  kill -TERM $pids 2>/dev/null || true
  while [ -n "$(emulation_pids)" ] && [ "$tries" -lt 30 ]; do
    sleep 0.1
    tries=$((tries + 1))
  done
  pids=$(emulation_pids)
  [ -n "$pids" ] || return 0
  # shellcheck disable=SC2086
  kill -KILL $pids 2>/dev/null || true
  tries=0
  while [ -n "$(emulation_pids)" ] && [ "$tries" -lt 50 ]; do
    sleep 0.1
    tries=$((tries + 1))
  done
}

remove_cgroup_directory() {
  local directory=$1 tries=0
  [ -d "$directory" ] || return 0
  # rmdir fails while the last killed task is still exiting.
  until rmdir "$directory" 2>/dev/null; do
    [ "$tries" -lt 50 ] ||
      die "cannot remove $directory: $(paste -sd' ' "$directory/cgroup.procs") still in it"
    sleep 0.1
    tries=$((tries + 1))
  done
}

teardown() {
  stop_processes
  rm -f "$(delayer_pid_file robot)" "$(delayer_pid_file cloud)"
  rm -f "$RUN_DIR/$cgroup.robot-delay.log" "$RUN_DIR/$cgroup.cloud-delay.log"
  remove_cgroup_directory "$cpu_dir"
  remove_cgroup_directory "$cpuacct_dir"
  local namespace
  for namespace in "$robot_ns" "$cloud_ns"; do
    if namespace_exists "$namespace"; then ip netns delete "$namespace"; fi
  done
  rm -f "$state_file" "$state_file.tmp"
}

command_down() {
  teardown
  echo "$PROGRAM: down: $prefix (cgroup $cgroup, namespaces $robot_ns $cloud_ns) removed"
}

# --- arguments -------------------------------------------------------------------------------

[ $# -gt 0 ] || usage_error "a command is needed"
command=$1
shift
case $command in
  -h | --help | help)
    usage
    exit 0
    ;;
  up | run | status | down) ;;
  *) usage_error "unknown command '$command'" ;;
esac

role=
while [ $# -gt 0 ]; do
  argument=$1
  case $argument in
    -h | --help)
      usage
      exit 0
      ;;
    --)
      shift
      break
      ;;
    --*=*)
      name=${argument%%=*} value=${argument#*=}
      shift
      set -- "$name" "$value" "$@"
      continue
      ;;
    --prefix) ;;
    --budget | --rate | --delay | --jitter | --loss | --subnet | --shaper)
      [ "$command" = up ] || usage_error "$argument is an option of 'up', not of '$command'"
      ;;
    -*) usage_error "unknown option '$argument'" ;;
    *)
      if [ "$command" != run ] || [ -n "$role" ]; then
        usage_error "unexpected argument '$argument'"
      fi
      case $argument in
        robot | camera | cloud) role=$argument ;;
        *) usage_error "the role must be robot, camera or cloud, not '$argument'" ;;
      esac
      shift
      continue
      ;;
  esac
  [ $# -ge 2 ] || usage_error "$argument needs a value"
  value=$2
  case $argument in
    --prefix) prefix=$value ;;
    --budget) budget=$value ;;
    --rate) rate=$value ;;
    --delay) delay=$value ;;
    --jitter) jitter=$value ;;
    --loss) loss=$value ;;
    --subnet) subnet=$value ;;
    --shaper) shaper=$value ;;
  esac
  shift 2
done

if [ "$command" = run ]; then
  [ -n "$role" ] || usage_error "run needs a role: robot, camera or cloud"
  [ $# -gt 0 ] || usage_error "run needs a command after --"
elif [ $# -gt 0 ]; then
  usage_error "unexpected argument '$1'"
fi

validate_prefix
derive_names
[ "$command" != up ] || validate_settings
require_system

case $command in
  up) command_up ;;
  run) command_run "$role" "$@" ;;
  status) command_status ;;
  down) command_down ;;
esac
