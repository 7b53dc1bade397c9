#!/usr/bin/env bash
# A real one-node Slurm cluster of this machine, for `cotbus campaign --backend slurm` and its
# tests: installs Debian's slurm-wlm and munge when missing (as root), writes a one-node
# slurm.conf from what `slurmd -C` reads off this machine, starts munged, slurmctld and slurmd,
# and waits until `sinfo` shows the node idle. Run as root; scripts/slurm-down.sh stops it.
# Accounting is off (no slurmdbd), so sacct has no records; cotbus says so and goes by the
# episodes each shard has left.
set -euo pipefail
if [ "$(id -u)" -ne 0 ]; then
  echo "slurm-up: run as root (it installs packages and starts the Slurm daemons)" >&2
  exit 1
fi
packages=(slurm-wlm munge)
missing=()
for p in "${packages[@]}"; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
done
if [ ${#missing[@]} -gt 0 ]; then
  apt-get update -qq
  DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends "${missing[@]}" >/dev/null
fi

idle() { [ "$(sinfo -h -o %t 2>/dev/null | head -1)" = "idle" ]; }
if pgrep -x slurmctld >/dev/null && pgrep -x slurmd >/dev/null && idle; then
  echo "slurm-up: the one-node cluster is already up"
  exit 0
fi

host=$(hostname -s)
mkdir -p /etc/slurm /var/spool/slurmctld /var/spool/slurmd /var/log/slurm /run/munge
chown munge:munge /run/munge
chmod 0755 /run/munge
if [ ! -s /etc/munge/munge.key ]; then
  mungekey --create --keyfile /etc/munge/munge.key
fi
chown munge:munge /etc/munge/munge.key
chmod 0400 /etc/munge/munge.key

# The node's line as slurmd reads this machine (CPUs, sockets, cores, memory).
node=$(slurmd -C | head -1)
cat > /etc/slurm/slurm.conf <<EOF
# Written by cotbus's scripts/slurm-up.sh: a one-node cluster of this machine.
ClusterName=cotbus
SlurmctldHost=${host}
SlurmUser=root
AuthType=auth/munge
MpiDefault=none
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
SwitchType=switch/none
ReturnToService=2
SchedulerType=sched/backfill
SelectType=select/cons_tres
SelectTypeParameters=CR_Core
AccountingStorageType=accounting_storage/none
JobAcctGatherType=jobacct_gather/none
JobCompType=jobcomp/none
StateSaveLocation=/var/spool/slurmctld
SlurmdSpoolDir=/var/spool/slurmd
SlurmctldPidFile=/run/slurmctld.pid
SlurmdPidFile=/run/slurmd.pid
SlurmctldLogFile=/var/log/slurm/slurmctld.log
SlurmdLogFile=/var/log/slurm/slurmd.log
# A task's SIGTERM comes this long before its SIGKILL: a cancelled campaign shard stops its
# constellation in that time.
KillWait=10
${node}
PartitionName=debug Nodes=ALL Default=YES MaxTime=INFINITE State=UP
EOF

pgrep -x munged >/dev/null || runuser -u munge -- /usr/sbin/munged
pgrep -x slurmctld >/dev/null || /usr/sbin/slurmctld
pgrep -x slurmd >/dev/null || /usr/sbin/slurmd

for _ in $(seq 1 120); do
  if idle; then
    echo "slurm-up: node ${host} is idle ($(sinfo -h -o '%c CPUs, partition %P'))"
    exit 0
  fi
  # A node that registered before the controller knew it comes back on its own
  # (ReturnToService=2); one marked down for another reason is resumed once.
  state=$(sinfo -h -o %t 2>/dev/null | head -1 || true)
  case "$state" in
    down*|drain*) scontrol update nodename="${host}" state=resume 2>/dev/null || true ;;
  esac
  sleep 0.5
done
echo "slurm-up: node ${host} is not idle after 60 s: $(sinfo 2>&1 | tail -1)" >&2
tail -5 /var/log/slurm/slurmctld.log /var/log/slurm/slurmd.log >&2 || true
exit 1
