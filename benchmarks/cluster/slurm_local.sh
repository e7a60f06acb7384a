#!/usr/bin/env bash
# A one-node SLURM cluster on this machine, so the path a user takes to their university's cluster
# (hydra/launcher=slurm, srun DDP) can be run and tested as it is (docs/cluster.md).
#
#   benchmarks/cluster/slurm_local.sh start    # install slurm-wlm + munge if missing, configure, start, wait idle
#   benchmarks/cluster/slurm_local.sh status   # daemons and sinfo; exit 0 only when the node is up
#   benchmarks/cluster/slurm_local.sh stop     # stop the slurmd, slurmctld and munged it started (pid files); nothing else
#
# Idempotent: start on a running cluster and stop on a stopped one do nothing and succeed. Needs root
# (it writes /etc/slurm/slurm.conf and starts system daemons); it never overwrites a slurm.conf it did
# not write. Environment: A2MAML_SLURM_PARTITION (default "local", the cluster's default partition, so
# the launcher's partition=null lands there), A2MAML_SLURM_STATE (default /var/lib/a2maml-slurm).
set -euo pipefail

PARTITION="${A2MAML_SLURM_PARTITION:-local}"
STATE="${A2MAML_SLURM_STATE:-/var/lib/a2maml-slurm}"
CONF=/etc/slurm/slurm.conf
MARK="# written by a2maml benchmarks/cluster/slurm_local.sh"
PORTS=(6817 6818)  # slurmctld, slurmd
NODE="$(hostname -s)"

die() { echo "slurm_local: error: $*" >&2; exit 1; }
say() { echo "slurm_local: $*"; }

need_root() {
  [[ "$(id -u)" == 0 ]] || die "must run as root (it installs packages, writes $CONF and starts system daemons); \
on a real cluster you do not need this script at all, see docs/cluster.md"
}

pid_alive() { [[ -f "$1" ]] && kill -0 "$(cat "$1")" 2>/dev/null; }

install_packages() {
  if command -v slurmctld >/dev/null && command -v slurmd >/dev/null && command -v munged >/dev/null; then
    return
  fi
  command -v apt-get >/dev/null || die "slurm-wlm and munge are not installed and this is not a Debian/Ubuntu \
system (no apt-get); install them with your package manager"
  say "installing slurm-wlm and munge (apt-get)"
  # bounded: a machine without a reachable package mirror fails in minutes, not hangs
  local apt_opts=(-q -o Acquire::http::Timeout=30 -o Acquire::Retries=1)
  DEBIAN_FRONTEND=noninteractive timeout 300 apt-get install -y "${apt_opts[@]}" slurm-wlm munge >"$STATE/apt.log" 2>&1 \
    || { timeout 180 apt-get update "${apt_opts[@]}" >>"$STATE/apt.log" 2>&1 &&  # stale package lists
         DEBIAN_FRONTEND=noninteractive timeout 300 apt-get install -y "${apt_opts[@]}" slurm-wlm munge \
           >>"$STATE/apt.log" 2>&1; } \
    || die "apt-get install slurm-wlm munge failed (no package mirror reachable?); see $STATE/apt.log"
}

write_config() {
  if [[ -f "$CONF" ]] && ! grep -qF "$MARK" "$CONF"; then
    die "$CONF exists and was not written by this script; refusing to overwrite a real cluster's configuration"
  fi
  # The node's real CPUs and memory, as slurmd itself reports them (a larger value would drain the node).
  local hw cpus mem
  hw="$(slurmd -C | head -1)"
  cpus="$(sed -n 's/.* CPUs=\([0-9]*\).*/\1/p' <<<"$hw")"
  mem="$(sed -n 's/.* RealMemory=\([0-9]*\).*/\1/p' <<<"$hw")"
  [[ -n "$cpus" && -n "$mem" ]] || die "could not read CPUs and memory from 'slurmd -C': $hw"
  mkdir -p /etc/slurm "$STATE/ctld" "$STATE/d" "$STATE/log"
  cat >"$CONF" <<EOF
$MARK
# A one-node cluster for testing; stop it with: benchmarks/cluster/slurm_local.sh stop
ClusterName=a2maml-local
SlurmctldHost=$NODE
SlurmUser=root
AuthType=auth/munge
SlurmctldPort=${PORTS[0]}
SlurmdPort=${PORTS[1]}
StateSaveLocation=$STATE/ctld
SlurmdSpoolDir=$STATE/d
SlurmctldPidFile=$STATE/slurmctld.pid
SlurmdPidFile=$STATE/slurmd.pid
SlurmctldLogFile=$STATE/log/slurmctld.log
SlurmdLogFile=$STATE/log/slurmd.log
# No cgroups in containers: track processes by their parent, bind nothing.
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
JobAcctGatherType=jobacct_gather/none
AccountingStorageType=accounting_storage/none
MpiDefault=none
SchedulerType=sched/backfill
# CPUs and memory are consumable, so two 1-CPU jobs run side by side on a 2-CPU node.
SelectType=select/cons_tres
SelectTypeParameters=CR_CPU_Memory
ReturnToService=2
SlurmdTimeout=60
KillWait=10
NodeName=$NODE CPUs=$cpus RealMemory=$mem State=UNKNOWN
PartitionName=$PARTITION Nodes=$NODE Default=YES MaxTime=INFINITE State=UP
EOF
}

ports_free() {
  local port
  for port in "${PORTS[@]}"; do
    if ss -ltnH "sport = :$port" 2>/dev/null | grep -q .; then
      die "port $port is taken by another process (ss -ltnp 'sport = :$port'); stop it or set other ports"
    fi
  done
}

foreign() {  # foreign NAME PIDFILE: the pids of NAME running that PIDFILE does not name (not started here)
  local mine=""
  if pid_alive "$2"; then mine="$(cat "$2")"; fi
  { pgrep -x "$1" || true; } | { grep -vx "${mine:-none}" || true; } | tr '\n' ' '
}

refuse_foreign() {  # refuse_foreign NAME PIDFILE: never start over a daemon this script did not start
  local pids; pids="$(foreign "$1" "$2")"
  [[ -z "$pids" ]] || die "a $1 this script did not start is running (pid $pids); it will not start over it or \
stop it: stop it yourself, or use the SLURM it belongs to"
}

start_munge() {
  if pid_alive "$STATE/munged.pid"; then return; fi
  refuse_foreign munged "$STATE/munged.pid"
  install -d -o munge -g munge -m 0755 /run/munge
  install -d -o munge -g munge -m 0700 /var/log/munge /var/lib/munge
  if [[ ! -s /etc/munge/munge.key ]]; then
    if command -v mungekey >/dev/null; then mungekey --create --force; else
      dd if=/dev/urandom of=/etc/munge/munge.key bs=1 count=1024 status=none; fi
    chown munge:munge /etc/munge/munge.key; chmod 0400 /etc/munge/munge.key
  fi
  runuser -u munge -- /usr/sbin/munged || die "munged did not start (see /var/log/munge/munged.log)"
  local pid; pid="$(cat /run/munge/munged.pid 2>/dev/null || pgrep -n -x -u munge munged)"
  [[ -n "$pid" ]] || die "munged started but its pid was not found"
  echo "$pid" > "$STATE/munged.pid"  # stop() stops this pid, and only it
  munge -n | unmunge >/dev/null || die "munge does not authenticate (munge -n | unmunge failed)"
}

node_state() { sinfo -h -n "$NODE" -o %T 2>/dev/null | head -1 | tr -d '*~#'; }

start() {
  need_root
  mkdir -p "$STATE"
  if pid_alive "$STATE/slurmctld.pid" && pid_alive "$STATE/slurmd.pid"; then
    say "already running"; status; return
  fi
  install_packages
  refuse_foreign slurmctld "$STATE/slurmctld.pid"
  refuse_foreign slurmd "$STATE/slurmd.pid"
  write_config
  start_munge
  pid_alive "$STATE/slurmctld.pid" || { ports_free; slurmctld || die "slurmctld did not start; see $STATE/log/slurmctld.log"; }
  pid_alive "$STATE/slurmd.pid" || slurmd || die "slurmd did not start; see $STATE/log/slurmd.log"
  local i state
  for i in $(seq 60); do
    state="$(node_state)"
    case "$state" in
      idle|mixed|allocated) say "node $NODE is $state in partition $PARTITION"; return ;;
      down|drained|draining|fail) scontrol update nodename="$NODE" state=resume 2>/dev/null || true ;;
    esac
    sleep 1
  done
  die "node $NODE did not become idle in 60 s (state: ${state:-unknown}); see $STATE/log/"
}

stop_pid() {  # stop_pid NAME PIDFILE: TERM, wait up to 20 s, then KILL
  local name="$1" file="$2" i
  pid_alive "$file" || { rm -f "$file"; return 0; }
  kill "$(cat "$file")" 2>/dev/null || true
  for i in $(seq 20); do pid_alive "$file" || { rm -f "$file"; return 0; }; sleep 1; done
  say "$name did not stop on TERM; killing it"; kill -9 "$(cat "$file")" 2>/dev/null || true; rm -f "$file"
}

stop() {
  need_root
  # Running jobs first, so no job step outlives the daemons.
  if pid_alive "$STATE/slurmctld.pid"; then scancel --full --state=RUNNING,PENDING --user=root 2>/dev/null || true; fi
  stop_pid slurmd "$STATE/slurmd.pid"
  stop_pid slurmctld "$STATE/slurmctld.pid"
  stop_pid munged "$STATE/munged.pid"
  # only the daemons started here (their pid files); job steps end with the jobs cancelled above
  local left="" name
  for name in slurmctld slurmd munged; do
    pid_alive "$STATE/$name.pid" && left+=" $name"
  done
  [[ -z "$left" ]] || die "daemons started here still running after stop:$left"
  say "stopped the slurmctld, slurmd and munged this script started (others, if any, left alone)"
}

status() {
  local up=0
  pid_alive "$STATE/slurmctld.pid" && echo "slurmctld: running" || { echo "slurmctld: stopped"; up=1; }
  pid_alive "$STATE/slurmd.pid" && echo "slurmd: running" || { echo "slurmd: stopped"; up=1; }
  pid_alive "$STATE/munged.pid" && echo "munged: running" || { echo "munged: stopped"; up=1; }
  [[ $up == 0 ]] && sinfo
  return $up
}

case "${1:-}" in
  start) start ;;
  stop) stop ;;
  status) status ;;
  *) echo "usage: $0 start|stop|status" >&2; exit 2 ;;
esac
