#!/usr/bin/env bash
# A real single-node Slurm cluster on localhost, started by hand (no systemd): what CI runs
# the Slurm test against (tests/slurm.rs), and what a developer can run to try
# `unitedvln slurm --submit` on one machine.
#
#   tools/slurm_local.sh start [--fresh]   install Debian's munge and Slurm if missing, write the
#                                          configuration, start munged, slurmctld and slurmd, and
#                                          wait until the node takes jobs (--fresh: wipe state
#                                          and logs first, so job ids start at 1 again)
#   tools/slurm_local.sh stop              cancel every job, stop the three daemons
#   tools/slurm_local.sh status            exit 0 when all three run and the node takes jobs
#   tools/slurm_local.sh env               print `export SLURM_CONF=...` for the clients
#
# Needs root (the daemons run as root, SlurmUser=root). Everything lives under
# $SLURM_LOCAL_ROOT (default /tmp/unitedvln-slurm); the only file written outside it is the
# symlink /etc/slurm/slurm.conf (when no slurm.conf is there; removed again by `stop`;
# SLURM_LOCAL_LINK_ETC=0 leaves /etc alone, and clients then need SLURM_CONF from `env`).
# Daemons are stopped through their PID files, never by name.
set -euo pipefail

ROOT=${SLURM_LOCAL_ROOT:-/tmp/unitedvln-slurm}
NODE=${SLURM_LOCAL_NODE:-localnode}
CTLD_PORT=${SLURM_LOCAL_CTLD_PORT:-6817}
SLURMD_PORT=${SLURM_LOCAL_SLURMD_PORT:-6818}
TIMEOUT=${SLURM_LOCAL_TIMEOUT:-60}
LINK_ETC=${SLURM_LOCAL_LINK_ETC:-1}
CONF=$ROOT/etc/slurm.conf
ETC_CONF=/etc/slurm/slurm.conf
PACKAGES=(munge slurmctld slurmd slurm-client)

say() { echo "slurm_local: $*" >&2; }
die() { say "$*"; exit 1; }

# A PID file's process, if it runs and is the daemon named (a zombie or a reused PID is not).
live_pid() {
    local pidfile=$1 comm=$2 pid state
    [ -f "$pidfile" ] || return 1
    pid=$(cat "$pidfile" 2>/dev/null) || return 1
    [[ "$pid" =~ ^[0-9]+$ ]] || return 1
    [ "$(cat "/proc/$pid/comm" 2>/dev/null)" = "$comm" ] || return 1
    state=$(awk '/^State:/ {print $2}' "/proc/$pid/status" 2>/dev/null)
    [ -n "$state" ] && [ "$state" != Z ] && [ "$state" != X ] || return 1
    echo "$pid"
}

# Polls a command until it succeeds, at most $TIMEOUT seconds.
wait_for() {
    local what=$1
    shift
    local deadline=$((SECONDS + TIMEOUT))
    until "$@" >/dev/null 2>&1; do
        [ $SECONDS -lt $deadline ] || die "timed out after ${TIMEOUT}s waiting for $what (logs: $ROOT/log)"
        sleep 0.2
    done
}

install_packages() {
    local missing=() p
    for p in "${PACKAGES[@]}"; do
        dpkg -s "$p" >/dev/null 2>&1 || missing+=("$p")
    done
    [ ${#missing[@]} -eq 0 ] && return 0
    command -v apt-get >/dev/null || die "missing ${missing[*]} and no apt-get to install them"
    say "installing ${missing[*]}"
    export DEBIAN_FRONTEND=noninteractive
    # Package lists are stored compressed (*_Packages.lz4): the glob must allow a suffix.
    if ! compgen -G "/var/lib/apt/lists/*_Packages*" >/dev/null \
        || ! apt-get install -y -qq --no-install-recommends "${missing[@]}" >/dev/null; then
        apt-get update -qq
        apt-get install -y -qq --no-install-recommends "${missing[@]}" >/dev/null
    fi
}

# The node's topology as slurmd itself sees it, so the node never goes INVAL over a mismatch.
node_line() {
    local line mem_mb
    line=$(slurmd -C 2>/dev/null | head -n 1) || die "slurmd -C failed"
    line=$(sed -E "s/^NodeName=[^ ]+/NodeName=$NODE NodeAddr=127.0.0.1/; s/ RealMemory=[0-9]+//" <<<"$line")
    # What the OS uses is not the jobs': 95 % of MemTotal.
    mem_mb=$(awk '/^MemTotal:/ {printf "%d", $2 / 1024 * 0.95}' /proc/meminfo)
    echo "$line RealMemory=$mem_mb"
}

write_config() {
    local host
    # slurmctld runs only where SlurmctldHost names this machine; the address avoids DNS.
    host=$(hostname -s)
    mkdir -p "$ROOT"/{etc,munge,run,state,spool,log}
    # munged refuses group- or world-writable directories (no sticky bit) and a socket
    # directory others cannot enter.
    chmod 0755 "$ROOT" "$ROOT"/{etc,munge,run,state,spool,log}
    : >"$ROOT/etc/plugstack.conf"
    cat >"$CONF.new" <<EOF
# Written by tools/slurm_local.sh: a single-node cluster on localhost.
ClusterName=unitedvln-local
SlurmctldHost=$host(127.0.0.1)
SlurmctldPort=$CTLD_PORT
SlurmdPort=$SLURMD_PORT
SlurmUser=root
SlurmdUser=root
AuthType=auth/munge
CredType=cred/munge
AuthInfo=socket=$ROOT/munge/munge.socket.2
StateSaveLocation=$ROOT/state
SlurmdSpoolDir=$ROOT/spool
SlurmctldPidFile=$ROOT/run/slurmctld.pid
SlurmdPidFile=$ROOT/run/slurmd.pid
SlurmctldLogFile=$ROOT/log/slurmctld.log
SlurmdLogFile=$ROOT/log/slurmd.log
PlugStackConfig=$ROOT/etc/plugstack.conf
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
MpiDefault=none
MailProg=/bin/true
SelectType=select/cons_tres
SelectTypeParameters=CR_CPU
# Without these a job waits 3 s before it is scheduled.
SchedulerParameters=batch_sched_delay=0
# A job whose afterok parent failed is cancelled instead of pending forever (22.05 reads
# this here, not in SchedulerParameters).
DependencyParameters=kill_invalid_depend
AccountingStorageType=accounting_storage/none
JobAcctGatherType=jobacct_gather/none
JobCompType=jobcomp/filetxt
JobCompLoc=$ROOT/log/jobcomp.txt
ReturnToService=2
# An impossible request fails at submission instead of pending forever.
EnforcePartLimits=ALL
MinJobAge=300
KillWait=10
$(node_line)
PartitionName=debug Nodes=$NODE Default=YES MaxTime=INFINITE State=UP
EOF
    if [ -f "$CONF" ] && cmp -s "$CONF" "$CONF.new"; then
        rm -f "$CONF.new"
        return 1
    fi
    mv "$CONF.new" "$CONF"
    return 0
}

link_etc() {
    [ "$LINK_ETC" = 1 ] || return 0
    if [ -L "$ETC_CONF" ] && [ "$(readlink "$ETC_CONF")" = "$CONF" ]; then
        return 0
    fi
    if [ -e "$ETC_CONF" ] || [ -L "$ETC_CONF" ]; then
        say "$ETC_CONF exists and is not ours: left alone (clients need SLURM_CONF=$CONF)"
        return 0
    fi
    mkdir -p "$(dirname "$ETC_CONF")"
    ln -s "$CONF" "$ETC_CONF"
}

start_munged() {
    live_pid "$ROOT/run/munged.pid" munged >/dev/null && return 0
    if [ ! -s "$ROOT/munge/munge.key" ]; then
        dd if=/dev/urandom of="$ROOT/munge/munge.key" bs=1024 count=1 status=none
    fi
    chmod 0400 "$ROOT/munge/munge.key"
    # 9>&-: the lock's descriptor must not leak into the daemon (munged keeps inherited
    # descriptors open, and the next start or stop would wait on the lock).
    munged --socket="$ROOT/munge/munge.socket.2" --key-file="$ROOT/munge/munge.key" \
        --pid-file="$ROOT/run/munged.pid" --log-file="$ROOT/log/munged.log" \
        --seed-file="$ROOT/munge/munge.seed" </dev/null >/dev/null 2>&1 9>&-
    wait_for munged live_pid "$ROOT/run/munged.pid" munged
}

node_takes_jobs() {
    local state
    state=$(SLURM_CONF=$CONF sinfo -h -n "$NODE" -o %t 2>/dev/null) || return 1
    [[ "$state" =~ ^(idle|mix|alloc) ]]
}

start() {
    local fresh=0
    [ "${1:-}" = --fresh ] && fresh=1
    [ "$(id -u)" = 0 ] || die "needs root (the daemons run as root)"
    install_packages
    mkdir -p "$ROOT"
    exec 9>"$ROOT/.lock"
    flock -w "$TIMEOUT" 9 || die "another slurm_local.sh holds $ROOT/.lock"
    if [ $fresh = 1 ]; then
        stop_daemons
        rm -rf "$ROOT"/{state,spool,log}
    fi
    local changed=0
    write_config && changed=1
    link_etc
    start_munged
    if [ $changed = 1 ]; then
        # A new configuration: the daemons must read it.
        stop_pid "$ROOT/run/slurmd.pid" slurmd
        stop_pid "$ROOT/run/slurmctld.pid" slurmctld
    fi
    if ! live_pid "$ROOT/run/slurmctld.pid" slurmctld >/dev/null; then
        local clear=()
        [ $fresh = 1 ] && clear=(-c)
        slurmctld -f "$CONF" "${clear[@]}" </dev/null >/dev/null 2>&1 9>&-
        wait_for slurmctld live_pid "$ROOT/run/slurmctld.pid" slurmctld
    fi
    if ! live_pid "$ROOT/run/slurmd.pid" slurmd >/dev/null; then
        slurmd -f "$CONF" -N "$NODE" </dev/null >/dev/null 2>&1 9>&-
        wait_for slurmd live_pid "$ROOT/run/slurmd.pid" slurmd
    fi
    wait_for "node $NODE to take jobs" node_takes_jobs
    say "up: node $NODE ($(SLURM_CONF=$CONF sinfo -h -n "$NODE" -o '%c CPUs, %m MB')), logs in $ROOT/log"
}

# SIGTERM through the PID file, SIGKILL after 20 s.
stop_pid() {
    local pidfile=$1 comm=$2 pid deadline
    pid=$(live_pid "$pidfile" "$comm") || return 0
    kill -TERM "$pid" 2>/dev/null || true
    deadline=$((SECONDS + 20))
    while live_pid "$pidfile" "$comm" >/dev/null; do
        if [ $SECONDS -ge $deadline ]; then
            kill -KILL "$pid" 2>/dev/null || true
            break
        fi
        sleep 0.1
    done
}

stop_daemons() {
    stop_pid "$ROOT/run/slurmd.pid" slurmd
    stop_pid "$ROOT/run/slurmctld.pid" slurmctld
    stop_pid "$ROOT/run/munged.pid" munged
}

stop() {
    [ -d "$ROOT" ] || return 0
    exec 9>"$ROOT/.lock"
    flock -w "$TIMEOUT" 9 || die "another slurm_local.sh holds $ROOT/.lock"
    if live_pid "$ROOT/run/slurmctld.pid" slurmctld >/dev/null; then
        SLURM_CONF=$CONF scancel --partition=debug 2>/dev/null || true
        local deadline=$((SECONDS + 20))
        while [ -n "$(SLURM_CONF=$CONF squeue -h -o %i 2>/dev/null)" ] && [ $SECONDS -lt $deadline ]; do
            sleep 0.2
        done
    fi
    stop_daemons
    if [ -L "$ETC_CONF" ] && [ "$(readlink "$ETC_CONF")" = "$CONF" ]; then
        rm -f "$ETC_CONF"
    fi
    say "stopped"
}

status() {
    local ok=0 d
    for d in munged slurmctld slurmd; do
        if pid=$(live_pid "$ROOT/run/$d.pid" "$d"); then
            echo "$d: running (pid $pid)"
        else
            echo "$d: not running"
            ok=3
        fi
    done
    if node_takes_jobs; then
        echo "node $NODE: takes jobs"
    else
        echo "node $NODE: not available"
        ok=3
    fi
    return $ok
}

case "${1:-}" in
start) start "${2:-}" ;;
stop) stop ;;
status) status ;;
env) echo "export SLURM_CONF=$CONF" ;;
*)
    echo "usage: $0 start [--fresh] | stop | status | env" >&2
    exit 2
    ;;
esac
