#!/usr/bin/env bash
# A one-node Slurm on this machine, for tests/test_slurm.py: Debian's slurm-wlm and munge, started by hand (no
# systemd, no cgroups), without accounting, everything under one folder.
#
#   bash tests/slurm_cluster.sh start <folder>    # installs slurm-wlm and munge if missing; prints SLURM_CONF=...
#   bash tests/slurm_cluster.sh stop <folder>
set -euo pipefail
action=$1
folder=$(realpath -m "$2")

if [ "$action" = stop ]; then
    for daemon in slurmd slurmctld; do
        [ -f "$folder/$daemon.pid" ] && kill "$(cat "$folder/$daemon.pid")" 2> /dev/null || true
    done
    [ -f "$folder/munged.pid" ] && kill "$(cat "$folder/munged.pid")" 2> /dev/null || true
    [ -f "$folder/munge.folder" ] && rm -rf "$(cat "$folder/munge.folder")"
    exit 0
fi

if ! command -v slurmctld > /dev/null || ! command -v munged > /dev/null; then
    apt-get install -y --no-install-recommends slurm-wlm munge > /dev/null 2>&1 ||
        { apt-get update > /dev/null && apt-get install -y --no-install-recommends slurm-wlm munge > /dev/null; }
fi
mkdir -p "$folder/state" "$folder/spool"
# munged runs as user munge: its folder outside $folder, which may be private to root (pytest's tmp_path is)
munge=$(mktemp -d /tmp/coda-munge.XXXXXX)
chown munge:munge "$munge"
chmod 755 "$munge"  # munged wants every user to reach its socket
[ -f /etc/munge/munge.key ] || { mungekey --create 2> /dev/null || /usr/sbin/create-munge-key -f; }

# munged as its own user, with its socket in the folder (every Slurm daemon and command finds it through slurm.conf)
socket="$munge/munge.socket"
runuser -u munge -- munged --socket="$socket" --pid-file="$munge/munged.pid" --log-file="$munge/munged.log" \
    --seed-file="$munge/munged.seed"
cp "$munge/munged.pid" "$folder/munged.pid"
echo "$munge" > "$folder/munge.folder"

node=$(slurmd -C | head -1)  # NodeName=<host> CPUs=... RealMemory=...: what this machine has
host=$(hostname -s)
cat > "$folder/slurm.conf" << EOF
ClusterName=ci
SlurmctldHost=$host
SlurmUser=root
SlurmdUser=root
AuthType=auth/munge
AuthInfo=socket=$socket,cred_expire=10
CredType=cred/munge
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
SelectType=select/cons_tres
SelectTypeParameters=CR_Core
MpiDefault=none
SwitchType=switch/none
JobAcctGatherType=jobacct_gather/none
AccountingStorageType=accounting_storage/none
JobCompType=jobcomp/none
StateSaveLocation=$folder/state
SlurmdSpoolDir=$folder/spool
SlurmctldPidFile=$folder/slurmctld.pid
SlurmdPidFile=$folder/slurmd.pid
SlurmctldLogFile=$folder/slurmctld.log
SlurmdLogFile=$folder/slurmd.log
SlurmctldPort=16817
SlurmdPort=16818
ReturnToService=2
KillWait=10
InactiveLimit=0
$node State=UNKNOWN
PartitionName=ci Nodes=ALL Default=YES MaxTime=INFINITE State=UP
EOF
export SLURM_CONF="$folder/slurm.conf"
slurmctld -f "$SLURM_CONF" -i
slurmd -f "$SLURM_CONF"
for _ in $(seq 60); do  # until the node takes jobs
    if sinfo -h -o %t 2> /dev/null | grep -q idle; then
        echo "SLURM_CONF=$SLURM_CONF"
        exit 0
    fi
    sleep 0.5
done
echo "the one-node Slurm did not come up; its logs: $folder/slurmctld.log, $folder/slurmd.log" >&2
sinfo >&2 || true
exit 1
