//! Starting, watching, restarting and stopping the four service processes of one constellation.

use crate::config::{ConstellationConfig, RestartPolicy, Topology};
use anyhow::{bail, Context, Result};
use ipc_schema::bus::{topic, Bus, ConstellationId};
use ipc_schema::rendezvous::Role;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

/// How long a service may take to announce its ports.
const READY_TIMEOUT: Duration = Duration::from_secs(30);
/// How long a service may take to exit after SIGTERM before it is killed.
const STOP_GRACE: Duration = Duration::from_secs(5);

/// What `cotbus status` reads about a running constellation (written by its supervisor).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct StateFile {
    pub id: String,
    pub supervisor_pid: u32,
    pub actor: String,
    #[serde(default = "default_reasoner")]
    pub reasoner: String,
    pub topology: String,
    pub services: Vec<ServiceState>,
}

fn default_reasoner() -> String {
    "oracle".into()
}

/// One service in the state file.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct ServiceState {
    pub name: String,
    pub pid: u32,
    pub started_unix: u64,
    pub restarts: u32,
    pub log: PathBuf,
}

/// Folder of a constellation's state file.
pub fn state_dir(id: &ConstellationId) -> PathBuf {
    PathBuf::from(format!("/tmp/cotbus/{}", id.as_str()))
}

/// Reads the state file of a constellation whose supervisor is still alive.
pub fn running_state(id: &ConstellationId) -> Option<StateFile> {
    let text = std::fs::read_to_string(state_dir(id).join("state.json")).ok()?;
    let state: StateFile = serde_json::from_str(&text).ok()?;
    pid_alive(state.supervisor_pid).then_some(state)
}

/// Whether a process exists.
pub fn pid_alive(pid: u32) -> bool {
    nix::sys::signal::kill(nix::unistd::Pid::from_raw(pid as i32), None).is_ok()
}

fn unix_now() -> u64 {
    SystemTime::now().duration_since(UNIX_EPOCH).map_or(0, |d| d.as_secs())
}

struct Service {
    role: Role,
    child: Child,
    started_unix: u64,
    restarts: u32,
    log: PathBuf,
}

/// A running constellation owned by this process.
pub struct Constellation {
    cfg: ConstellationConfig,
    id: ConstellationId,
    bus: Option<Bus>,
    lifecycle: Option<iceoryx2::port::listener::Listener<ipc_schema::bus::Svc>>,
    services: BTreeMap<Role, Service>,
    bin_dir: PathBuf,
    log_dir: PathBuf,
    stopped: bool,
}

/// The folder holding the service binaries: `$COTBUS_BIN_DIR`, else the one this binary runs
/// from (its parent for a test binary in `target/<profile>/deps`).
pub fn bin_dir() -> Result<PathBuf> {
    if let Some(dir) = std::env::var_os("COTBUS_BIN_DIR") {
        return Ok(PathBuf::from(dir));
    }
    let exe = std::env::current_exe().context("cannot locate the cotbus binary")?;
    let dir = exe.parent().map(Path::to_path_buf).unwrap_or_default();
    Ok(if dir.file_name().is_some_and(|n| n == "deps") {
        dir.parent().map(Path::to_path_buf).unwrap_or(dir)
    } else {
        dir
    })
}

impl Constellation {
    /// Spawns the four services and waits until each has announced its ports.
    pub fn start(cfg: &ConstellationConfig) -> Result<Self> {
        let id = ConstellationId::new(&cfg.id)?;
        if cotbus_actor::guard::Guard::parse(&cfg.guard).is_none() {
            bail!("unknown guard {:?}; use none or entity", cfg.guard);
        }
        if let Some(llm) = &cfg.llm {
            // The supervisor checks policy specs itself, so it reads the same settings.
            std::env::set_var("COTBUS_LLM_ENDPOINT", &llm.endpoint);
            std::env::set_var("COTBUS_LLM_MODEL", &llm.model);
        }
        // The same check the actor makes at start (weights present for a learned one), made
        // here so a bad name fails before any process starts.
        cotbus_actor::decoder_by_name(&cfg.actor).map_err(anyhow::Error::msg)?;
        cotbus_reasoner::service::CotWriter::by_name(&cfg.reasoner).map_err(anyhow::Error::msg)?;
        cotbus_interceptor::PolicySpec::parse(&cfg.policy)
            .map_err(anyhow::Error::from)
            .and_then(|s| cotbus_interceptor::build_policy(&s).map(|_| ()).map_err(anyhow::Error::from))
            .with_context(|| format!("policy {:?} in the constellation config", cfg.policy))?;
        if let Some(state) = running_state(&id) {
            bail!(
                "constellation {} is already up (supervisor pid {}); stop it with `cotbus down --id {}`",
                id.as_str(),
                state.supervisor_pid,
                id.as_str()
            );
        }
        // Whatever a crashed predecessor of this id left behind goes first.
        id.remove_leftovers();
        let log_dir = cfg.log_dir.join(id.as_str());
        std::fs::create_dir_all(&log_dir).with_context(|| format!("cannot create log folder {}", log_dir.display()))?;
        let bus = Bus::open(&id, "supervisor")?;
        let lifecycle = bus.listener(topic::LIFECYCLE)?;
        let mut c = Constellation {
            cfg: cfg.clone(),
            id,
            bus: Some(bus),
            lifecycle: Some(lifecycle),
            services: BTreeMap::new(),
            bin_dir: bin_dir()?,
            log_dir,
            stopped: false,
        };
        for role in Role::ALL {
            let service = c.spawn(role, 0)?;
            c.services.insert(role, service);
        }
        if let Err(e) = c.wait_ready(&Role::ALL) {
            c.stop();
            return Err(e);
        }
        c.write_state()?;
        Ok(c)
    }

    /// The id.
    pub fn id(&self) -> &ConstellationId {
        &self.id
    }

    /// The config it was started with.
    pub fn config(&self) -> &ConstellationConfig {
        &self.cfg
    }

    /// The supervisor's bus node (for clients of the episode and control services).
    pub fn bus(&self) -> &Bus {
        self.bus.as_ref().expect("bus lives until stop")
    }

    /// PIDs of the services, by name.
    pub fn pids(&self) -> BTreeMap<String, u32> {
        self.services.values().map(|s| (s.role.binary().to_string(), s.child.id())).collect()
    }

    fn args(&self, role: Role) -> Vec<String> {
        let mut a = vec!["--id".to_string(), self.id.as_str().to_string()];
        let direct = self.cfg.topology == Topology::Direct;
        if role == Role::Simulator && self.cfg.render {
            a.push("--render".into());
        }
        match role {
            Role::Reasoner => {
                a.extend(["--reasoner".to_string(), self.cfg.reasoner.clone()]);
                if direct {
                    a.push("--direct".into());
                }
            }
            Role::Simulator if direct => a.push("--direct".into()),
            Role::Interceptor => a.extend(["--policy".to_string(), self.cfg.policy.clone()]),
            Role::Actor => a.extend([
                "--decoder".to_string(),
                self.cfg.actor.clone(),
                "--guard".to_string(),
                self.cfg.guard.clone(),
            ]),
            _ => {}
        }
        a
    }

    fn spawn(&self, role: Role, restarts: u32) -> Result<Service> {
        let bin = self.bin_dir.join(role.binary());
        let log = self.log_dir.join(format!("{}.log", role.name()));
        let out = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&log)
            .with_context(|| format!("cannot open log {}", log.display()))?;
        let err = out.try_clone()?;
        let mut cmd = Command::new(&bin);
        cmd.args(self.args(role)).stdin(Stdio::null()).stdout(out).stderr(err);
        if let Some(llm) = &self.cfg.llm {
            cmd.env("COTBUS_LLM_ENDPOINT", &llm.endpoint).env("COTBUS_LLM_MODEL", &llm.model);
        }
        // SAFETY: prctl is async-signal-safe; it makes the kernel SIGTERM the service when the
        // supervisor dies, even by SIGKILL, so no service outlives it as an orphan.
        unsafe {
            cmd.pre_exec(|| {
                libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGTERM);
                Ok(())
            });
        }
        let child = cmd.spawn().with_context(|| format!("cannot start {}", bin.display()))?;
        tracing::info!(service = role.name(), pid = child.id(), "started");
        Ok(Service { role, child, started_unix: unix_now(), restarts, log })
    }

    /// Waits until every role in `roles` announced itself on the lifecycle event.
    fn wait_ready(&mut self, roles: &[Role]) -> Result<()> {
        let mut missing: Vec<Role> = roles.to_vec();
        let deadline = Instant::now() + READY_TIMEOUT;
        let lifecycle = self.lifecycle.as_ref().expect("listener lives until stop");
        while !missing.is_empty() {
            let now = Instant::now();
            if now >= deadline {
                bail!("services did not come up within {READY_TIMEOUT:?}: {}", names(&missing));
            }
            let _ = lifecycle.timed_wait(
                |ev| {
                    if let Some(r) = Role::from_event(ev.id.as_value()) {
                        missing.retain(|m| *m != r);
                    }
                },
                (deadline - now).min(Duration::from_millis(200)),
            );
            for r in &missing {
                if let Some(s) = self.services.get_mut(r) {
                    if let Ok(Some(status)) = s.child.try_wait() {
                        bail!("{} exited during start-up ({status}); see {}", r.binary(), s.log.display());
                    }
                }
            }
        }
        Ok(())
    }

    /// Reaps exited services and restarts them by the restart policy. Returns the roles that were
    /// restarted (the caller re-runs whatever was in flight). Fails when a service exited and may
    /// not be restarted.
    pub fn check(&mut self) -> Result<Vec<Role>> {
        let mut restarted = Vec::new();
        let roles: Vec<Role> = self.services.keys().copied().collect();
        for role in roles {
            let status = match self.services.get_mut(&role).map(|s| s.child.try_wait()) {
                Some(Ok(Some(status))) => status,
                _ => continue,
            };
            let svc = &self.services[&role];
            let failed = !status.success();
            let allowed = match self.cfg.restart.policy {
                RestartPolicy::Never => false,
                RestartPolicy::OnFailure => failed,
                RestartPolicy::Always => true,
            };
            if !allowed {
                bail!(
                    "{} exited ({status}) and the restart policy does not restart it; see {}",
                    role.binary(),
                    svc.log.display()
                );
            }
            if svc.restarts >= self.cfg.restart.max_restarts {
                bail!(
                    "{} exited ({status}) after {} restarts, the maximum; see {}",
                    role.binary(),
                    svc.restarts,
                    svc.log.display()
                );
            }
            let restarts = svc.restarts + 1;
            let backoff = Duration::from_millis(self.cfg.restart.backoff_ms.saturating_mul(1 << (restarts - 1).min(6)));
            tracing::warn!(service = role.name(), %status, restarts, ?backoff, "service exited; restarting");
            std::thread::sleep(backoff);
            let service = self.spawn(role, restarts)?;
            self.services.insert(role, service);
            self.wait_ready(&[role])?;
            restarted.push(role);
        }
        if !restarted.is_empty() {
            self.write_state()?;
        }
        Ok(restarted)
    }

    fn write_state(&self) -> Result<()> {
        let state = StateFile {
            id: self.id.as_str().to_string(),
            supervisor_pid: std::process::id(),
            actor: self.cfg.actor.clone(),
            reasoner: self.cfg.reasoner.clone(),
            topology: format!("{:?}", self.cfg.topology).to_lowercase(),
            services: self
                .services
                .values()
                .map(|s| ServiceState {
                    name: s.role.binary().to_string(),
                    pid: s.child.id(),
                    started_unix: s.started_unix,
                    restarts: s.restarts,
                    log: s.log.clone(),
                })
                .collect(),
        };
        let dir = state_dir(&self.id);
        std::fs::create_dir_all(&dir)?;
        let tmp = dir.join("state.json.tmp");
        std::fs::write(&tmp, serde_json::to_vec_pretty(&state)?)?;
        std::fs::rename(&tmp, dir.join("state.json"))?;
        Ok(())
    }

    /// Stops every service (SIGTERM, then SIGKILL after a grace period), removes this
    /// constellation's shared memory and its state file.
    pub fn stop(&mut self) {
        if self.stopped {
            return;
        }
        self.stopped = true;
        for s in self.services.values() {
            let _ = nix::sys::signal::kill(
                nix::unistd::Pid::from_raw(s.child.id() as i32),
                nix::sys::signal::Signal::SIGTERM,
            );
        }
        let deadline = Instant::now() + STOP_GRACE;
        for s in self.services.values_mut() {
            loop {
                match s.child.try_wait() {
                    Ok(Some(_)) | Err(_) => break,
                    Ok(None) if Instant::now() >= deadline => {
                        tracing::warn!(service = s.role.name(), "did not stop in time; killing");
                        let _ = s.child.kill();
                        let _ = s.child.wait();
                        break;
                    }
                    Ok(None) => std::thread::sleep(Duration::from_millis(20)),
                }
            }
        }
        // Our own ports go before the files are swept.
        self.lifecycle = None;
        self.bus = None;
        let removed = self.id.remove_leftovers();
        tracing::info!(id = self.id.as_str(), removed, "constellation stopped");
        let _ = std::fs::remove_dir_all(state_dir(&self.id));
        let _ = std::fs::remove_dir("/tmp/cotbus");
    }

    /// Kills one service with SIGKILL (for crash drills: `cotbus kill` and the tests).
    pub fn kill_service(&mut self, role: Role) -> Result<u32> {
        let s = self.services.get_mut(&role).context("no such service")?;
        let pid = s.child.id();
        s.child.kill()?;
        Ok(pid)
    }
}

impl Drop for Constellation {
    fn drop(&mut self) {
        self.stop();
    }
}

fn names(roles: &[Role]) -> String {
    roles.iter().map(|r| r.binary()).collect::<Vec<_>>().join(", ")
}
