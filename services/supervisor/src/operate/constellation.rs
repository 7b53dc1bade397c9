//! Starting, watching, restarting and stopping the four service processes of one constellation.

use crate::config::{ConstellationConfig, RestartPolicy, Topology};
use crate::runtime::ProcessIdentity;
use anyhow::{bail, Context, Result};
use ipc_schema::bus::{topic, Bus, ConstellationId};
use ipc_schema::names::{Actor, ActorKind, ReasonerKind, WorldKind};
use ipc_schema::rendezvous::Role;
use serde::{Deserialize, Serialize};
use std::collections::{BTreeMap, VecDeque};
use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

/// How long a service may take to announce its ports.
const READY_TIMEOUT: Duration = Duration::from_secs(30);
/// How long a service may take to exit after SIGTERM before it is killed. Every service checks
/// for termination at least every second, mid-episode included, so this is rarely reached.
const STOP_GRACE: Duration = Duration::from_millis(1500);
/// How long a stop waits for attached peers to drop their ports: a peer notices within its
/// poll (the Python package's is 500 ms) and lets go at once.
const PEER_DETACH: Duration = Duration::from_secs(3);
/// The signing key's file in the state folder (CoTs and action chunks).
const KEY_FILE: &str = "signing.key";
/// The control key's file in the state folder (policy changes, episode requests).
const CONTROL_KEY_FILE: &str = "control.key";

/// Constellation `id`'s control key, read from its private state folder; `None` for one that has
/// none (an unkeyed interceptor and simulator take untagged requests).
pub fn control_key(id: &ConstellationId) -> Result<Option<ipc_schema::sign::SigningKey>> {
    let file = state_dir(id).join(CONTROL_KEY_FILE);
    if !file.exists() {
        return Ok(None);
    }
    Ok(Some(ipc_schema::sign::SigningKey::load(&file)?))
}

/// What `cotbus status` reads about a running constellation (written by its supervisor).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct StateFile {
    pub id: String,
    pub supervisor_pid: u32,
    pub actor: Actor,
    #[serde(default = "default_reasoner")]
    pub reasoner: ReasonerKind,
    pub topology: Topology,
    /// The world the simulator serves.
    #[serde(default = "lite_world")]
    pub world: WorldKind,
    /// The actor's guard and its reaction to a rejected CoT.
    #[serde(default = "no_guard")]
    pub guard: ipc_schema::Guard,
    #[serde(default = "execute")]
    pub on_reject: ipc_schema::Reaction,
    /// The supervisor as it ran when it wrote this: nothing is signalled on the strength of a
    /// pid alone (the kernel reuses pids; a file may be planted).
    #[serde(default)]
    pub supervisor: Option<ProcessIdentity>,
    pub services: Vec<ServiceState>,
    /// Whether every service announced its ports (false while starting up: the pids are written
    /// first, so a successor can clean up after a supervisor killed during start-up).
    #[serde(default)]
    pub ready: bool,
    /// The roles the supervisor waits for an external peer to fill (`--actor external`): a peer
    /// attaches when its role is listed here, writes its [`external_file`] and announces itself.
    #[serde(default)]
    pub awaiting: Vec<String>,
    /// The external peers that announced themselves, by role.
    #[serde(default)]
    pub external: Vec<ExternalPeer>,
    /// Who fills the interceptor's role (an external one runs policies of its own).
    #[serde(default)]
    pub interceptor: ipc_schema::Slot,
    /// Drawn at every start: a peer tells this constellation from the next one of its id by it
    /// (one supervisor process may start several in turn, as the tests do).
    #[serde(default)]
    pub instance: u64,
}

/// A process of the user's that fills a role the supervisor does not start, as it announced
/// itself: in its [`external_file`] (`{"name": NAME, "pid": PID}`), then on the lifecycle event
/// with its role's id.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ExternalPeer {
    pub role: String,
    pub name: String,
    pub pid: u32,
    /// The peer's process when it announced itself (a pid alone is reused by the kernel).
    #[serde(default)]
    pub identity: Option<ProcessIdentity>,
}

/// The file in the state folder through which an external peer of `role` names itself.
pub fn external_file(role: Role) -> String {
    format!("external-{}.json", role.name())
}

/// How long the supervisor waits for an external peer to announce itself (at start, and after
/// the one it had exited).
const EXTERNAL_TIMEOUT: Duration = Duration::from_secs(120);

fn lite_world() -> WorldKind {
    WorldKind::Lite
}

fn default_reasoner() -> ReasonerKind {
    ReasonerKind::Oracle
}

fn no_guard() -> ipc_schema::Guard {
    ipc_schema::Guard::None
}

fn execute() -> ipc_schema::Reaction {
    ipc_schema::Reaction::Execute
}

/// One service in the state file.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct ServiceState {
    pub name: String,
    pub pid: u32,
    pub started_unix: u64,
    pub restarts: u32,
    pub log: PathBuf,
    /// The service's process (its start time, and the binary it was started as).
    #[serde(default)]
    pub identity: Option<ProcessIdentity>,
}

/// Folder of a constellation's state file (in the private runtime directory).
pub fn state_dir(id: &ConstellationId) -> PathBuf {
    crate::runtime::state_path(id.as_str())
}

fn read_state(id: &ConstellationId) -> Option<StateFile> {
    let text = std::fs::read_to_string(state_dir(id).join("state.json")).ok()?;
    serde_json::from_str(&text).ok()
}

impl StateFile {
    /// Whether the supervisor that wrote this still runs: the same process, not a pid reused.
    pub fn supervisor_runs(&self) -> bool {
        self.supervisor.as_ref().is_some_and(|p| p.pid == self.supervisor_pid && p.is_running())
    }

    /// The supervisor's pid, when it runs and is the `cotbus` binary: the only process `cotbus
    /// down` signals.
    pub fn signallable_supervisor(&self) -> Option<u32> {
        let p = self.supervisor.as_ref()?;
        (self.supervisor_runs() && p.exe.file_name().is_some_and(|n| n == "cotbus")).then_some(p.pid)
    }
}

impl ServiceState {
    /// The service's pid, when the process recorded runs and is the cotbus service binary of
    /// this entry: the only processes a clean-up signals.
    pub fn signallable(&self) -> Option<u32> {
        let p = self.identity.as_ref()?;
        let binary = p.exe.file_name().is_some_and(|n| n == self.name.as_str());
        let service = Role::ALL.iter().any(|r| r.binary() == self.name);
        (binary && service && p.pid == self.pid && p.is_running()).then_some(p.pid)
    }
}

/// Reads the state file of a constellation that is up: its supervisor running, its services ready.
pub fn running_state(id: &ConstellationId) -> Option<StateFile> {
    read_state(id).filter(|state| state.ready && state.supervisor_runs())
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
    /// Restarts since the constellation started.
    restarts: u32,
    /// When the restarts inside the intensity window happened.
    recent_restarts: VecDeque<Instant>,
    log: PathBuf,
    identity: Option<ProcessIdentity>,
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
    /// The policies a (re)started interceptor is given: the config's at first, then the last
    /// ones set (`policies.json`), with the generations it ran at.
    policies: crate::control::Policies,
    /// The external peers filling roles not started here, by role.
    external: BTreeMap<Role, ExternalPeer>,
    /// The role waited for now, listed in the state file: a peer attaches only then, after the
    /// other services are up and its previous announcement is gone.
    awaiting: Option<Role>,
    /// [`StateFile::instance`].
    instance: u64,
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
        // The same loads the actor and the reasoner make at start (the weights of a learned one),
        // made here so missing or broken weights fail before any process starts.
        if cfg.actor.is_external() {
            if cfg.guard != ipc_schema::Guard::None {
                bail!("--guard {} runs in cotbus-actor; an external actor runs its own checks", cfg.guard);
            }
        } else {
            cotbus_actor::decoder(cfg.actor.clone())?;
        }
        if cfg.on_reject == ipc_schema::Reaction::Fallback {
            cotbus_actor::decoder(ActorKind::Control).context("--on-reject fallback")?;
        }
        if cfg.reasoner == ReasonerKind::External {
            // A peer writes one CoT a cycle and is not asked again.
            if cfg.guard == ipc_schema::Guard::Consistency || cfg.on_reject == ipc_schema::Reaction::Regenerate {
                bail!("an external reasoner writes one CoT a cycle: --guard consistency and --on-reject regenerate need cotbus-reasoner");
            }
        } else {
            cotbus_reasoner::service::CotWriter::load(cfg.reasoner)?;
        }
        if cfg.interceptor.is_external() {
            if cfg.topology == Topology::Direct {
                bail!("the direct topology has no interceptor; an external one needs the intercepted topology");
            }
            if cfg.policy != "passthrough" {
                bail!(
                    "an external interceptor starts with its own policy; set {:?} once it is up (`cotbus policy set`)",
                    cfg.policy
                );
            }
        }
        cotbus_interceptor::PolicySpec::parse(&cfg.policy)
            .map_err(anyhow::Error::from)
            .and_then(|s| {
                cotbus_interceptor::build_policy_with(&s, cfg.llm_endpoint().as_ref())
                    .map(|_| ())
                    .map_err(anyhow::Error::from)
            })
            .with_context(|| format!("policy {:?} in the constellation config", cfg.policy))?;
        if let Some(state) = read_state(&id).filter(StateFile::supervisor_runs) {
            let how = if state.ready {
                "is already up".to_string()
            } else if !state.awaiting.is_empty() {
                format!("is starting, waiting for an external {}", state.awaiting.join(", "))
            } else {
                "is starting".to_string()
            };
            bail!(
                "constellation {} {how} (supervisor pid {}); stop it with `cotbus down --id {}`",
                id.as_str(),
                state.supervisor_pid,
                id.as_str()
            );
        }
        // Whatever a crashed predecessor of this id left behind goes first: its services, if
        // any still run, then its shared memory and state.
        reap_stale(&id);
        let cot_policy = cotbus_interceptor::PolicySpec::parse(&cfg.policy)?.to_short();
        // The config's folder, else `$COTBUS_LOG_DIR` (the test suite points it at a scratch
        // folder, so tests leave no logs in the runtime directory), else the runtime directory.
        let env_logs = std::env::var_os("COTBUS_LOG_DIR").filter(|d| !d.is_empty()).map(PathBuf::from);
        let log_dir = crate::runtime::log_dir(id.as_str(), cfg.log_dir.as_deref().or(env_logs.as_deref()))?;
        // The constellation's signing key, drawn fresh: a file in the private state folder that
        // only the reasoner and the actor are told of (never the interceptor, never argv).
        let state = crate::runtime::state_dir(id.as_str())?;
        let mut key = [0u8; ipc_schema::sign::KEY_LEN];
        getrandom::fill(&mut key).map_err(|e| anyhow::anyhow!("drawing the signing key: {e}"))?;
        crate::runtime::write_atomically(&state, KEY_FILE, &key)?;
        getrandom::fill(&mut key).map_err(|e| anyhow::anyhow!("drawing the control key: {e}"))?;
        crate::runtime::write_atomically(&state, CONTROL_KEY_FILE, &key)?;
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
            policies: crate::control::Policies::initial(&cot_policy, "passthrough"),
            external: BTreeMap::new(),
            awaiting: None,
            instance: {
                let mut b = [0u8; 8];
                getrandom::fill(&mut b).map_err(|e| anyhow::anyhow!("drawing the instance id: {e}"))?;
                u64::from_le_bytes(b)
            },
            stopped: false,
        };
        c.policies.store(&c.id)?;
        let external = c.external_roles();
        let started: Vec<Role> = Role::ALL.into_iter().filter(|r| !external.contains(r)).collect();
        for &role in &started {
            let service = c.spawn(role, 0)?;
            c.services.insert(role, service);
        }
        // Written before the services are ready, so a supervisor killed during start-up still
        // leaves the pids its successor (or `cotbus down --stale`) needs to clean up.
        c.write_state(false)?;
        let ready = c.wait_ready(&started).and_then(|()| external.iter().try_for_each(|&role| c.wait_external(role)));
        if let Err(e) = ready {
            c.stop();
            return Err(e);
        }
        c.write_state(true)?;
        Ok(c)
    }

    /// The roles an external peer fills.
    fn external_roles(&self) -> Vec<Role> {
        let mut roles = Vec::new();
        if self.cfg.reasoner == ReasonerKind::External {
            roles.push(Role::Reasoner);
        }
        if self.cfg.interceptor.is_external() {
            roles.push(Role::Interceptor);
        }
        if self.cfg.actor.is_external() {
            roles.push(Role::Actor);
        }
        roles
    }

    /// Waits for an external peer to fill `role`: the state file lists the role as awaited, the
    /// peer writes its [`external_file`] and announces itself on the lifecycle event. A peer
    /// whose name is not the one asked for (`external:NAME`) is refused.
    fn wait_external(&mut self, role: Role) -> Result<()> {
        let file = state_dir(&self.id).join(external_file(role));
        let _ = std::fs::remove_file(&file);
        self.external.remove(&role);
        self.awaiting = Some(role);
        let waited = self.wait_for_announcement(role, &file);
        self.awaiting = None;
        waited
    }

    /// [`Self::wait_external`] once the state file lists `role` as awaited.
    fn wait_for_announcement(&mut self, role: Role, file: &Path) -> Result<()> {
        self.write_state(false)?;
        let expected = match (role, &self.cfg.actor, &self.cfg.interceptor) {
            (Role::Actor, Actor::External(name), _) => name.clone(),
            (Role::Interceptor, _, ipc_schema::Slot::External(name)) => name.clone(),
            (Role::Reasoner, _, _) => self.cfg.reasoner_peer.clone(),
            _ => None,
        };
        // The user has to act: say so where they look, not only in the log.
        eprintln!(
            "constellation {}: waiting up to {} s for an external {} to announce itself",
            self.id.as_str(),
            EXTERNAL_TIMEOUT.as_secs(),
            role.name()
        );
        let deadline = Instant::now() + EXTERNAL_TIMEOUT;
        let lifecycle = self.lifecycle.as_ref().expect("listener lives until stop");
        loop {
            let mut announced = false;
            let _ = lifecycle.timed_wait(
                |ev| announced |= Role::from_event(ev.id.as_value()) == Some(role),
                Duration::from_millis(200),
            );
            if announced || file.exists() {
                if let Some(peer) = read_external(file, role)? {
                    if let Some(want) = &expected {
                        if &peer.name != want {
                            bail!(
                                "the external {} announced itself as {:?}, not {want:?} (asked for external:{want})",
                                role.name(),
                                peer.name
                            );
                        }
                    }
                    tracing::info!(
                        role = role.name(),
                        name = peer.name.as_str(),
                        pid = peer.pid,
                        "external peer ready"
                    );
                    // From here on the role is the peer that announced itself: records name it,
                    // and a peer that replaces it must have its name.
                    match role {
                        Role::Actor => self.cfg.actor = Actor::External(Some(peer.name.clone())),
                        Role::Interceptor => self.cfg.interceptor = ipc_schema::Slot::External(Some(peer.name.clone())),
                        Role::Reasoner => self.cfg.reasoner_peer = Some(peer.name.clone()),
                        _ => {}
                    }
                    self.external.insert(role, peer);
                    return Ok(());
                }
            }
            if Instant::now() >= deadline {
                bail!(
                    "no external {} announced itself within {EXTERNAL_TIMEOUT:?}; start one against this \
                     constellation (e.g. `python python/examples/{}.py --id {}`)",
                    role.name(),
                    match role {
                        Role::Reasoner => "goal_reasoner",
                        Role::Interceptor => "swap_policy",
                        _ => "skill_actor",
                    },
                    self.id.as_str()
                );
            }
        }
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
        if role == Role::Simulator {
            a.extend(["--world".to_string(), self.cfg.world.to_string()]);
        }
        if role == Role::Simulator && self.cfg.record {
            a.push("--record".into());
        }
        match role {
            Role::Reasoner => {
                a.extend(["--reasoner".to_string(), self.cfg.reasoner.to_string()]);
                a.extend(["--copies".to_string(), self.cfg.guard.copies().to_string()]);
                if direct {
                    a.push("--direct".into());
                }
            }
            Role::Simulator if direct => a.push("--direct".into()),
            Role::Simulator => {}
            Role::Interceptor => {
                a.extend([
                    "--policy".to_string(),
                    self.policies.cot.spec.clone(),
                    "--generation".to_string(),
                    self.policies.cot.generation.to_string(),
                    "--instruction-policy".to_string(),
                    self.policies.instruction.spec.clone(),
                    "--instruction-generation".to_string(),
                    self.policies.instruction.generation.to_string(),
                ]);
                // Settings travel as arguments, never through this process's environment.
                if let Some(llm) = &self.cfg.llm {
                    a.extend([
                        "--llm-endpoint".to_string(),
                        llm.endpoint.clone(),
                        "--llm-model".to_string(),
                        llm.model.clone(),
                    ]);
                }
            }
            Role::Actor => a.extend([
                "--decoder".to_string(),
                self.cfg.actor.to_string(),
                "--guard".to_string(),
                self.cfg.guard.to_string(),
                "--on-reject".to_string(),
                self.cfg.on_reject.to_string(),
            ]),
        }
        if matches!(role, Role::Reasoner | Role::Actor | Role::Simulator) {
            a.extend(["--key-file".to_string(), state_dir(&self.id).join(KEY_FILE).display().to_string()]);
        }
        if matches!(role, Role::Interceptor | Role::Simulator) {
            a.extend([
                "--control-key-file".to_string(),
                state_dir(&self.id).join(CONTROL_KEY_FILE).display().to_string(),
            ]);
        }
        a
    }

    fn spawn(&self, role: Role, restarts: u32) -> Result<Service> {
        let bin = self.bin_dir.join(role.binary());
        let log = self.log_dir.join(format!("{}.log", role.name()));
        let out = crate::runtime::open_append(&log).context("opening a service log")?;
        let err = out.try_clone()?;
        let mut cmd = Command::new(&bin);
        cmd.args(self.args(role)).stdin(Stdio::null()).stdout(out).stderr(err);
        let parent = std::process::id() as libc::pid_t;
        // SAFETY: prctl and getppid are async-signal-safe; prctl makes the kernel SIGTERM the
        // service when the supervisor dies, even by SIGKILL, so no service outlives it as an
        // orphan. A supervisor that died before the prctl took effect is caught by the parent
        // check (the child was re-parented), and the service never starts.
        unsafe {
            cmd.pre_exec(move || {
                libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGTERM);
                if libc::getppid() != parent {
                    libc::_exit(1);
                }
                Ok(())
            });
        }
        let child = cmd.spawn().with_context(|| format!("cannot start {}", bin.display()))?;
        tracing::info!(service = role.name(), pid = child.id(), "started");
        // The child may not have exec'd yet: its start time is already its own, its executable
        // is the binary it was started as.
        let identity = ProcessIdentity::of(child.id())
            .map(|p| ProcessIdentity { exe: bin.canonicalize().unwrap_or_else(|_| bin.clone()), ..p });
        Ok(Service { role, child, started_unix: unix_now(), restarts, recent_restarts: VecDeque::new(), log, identity })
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
            // Restart intensity (as OTP's supervisors count it): at most `max_restarts` in any
            // `window_s`, so a service that crashes now and then is always brought back and one
            // that crashes in a loop is given up on.
            let window = Duration::from_secs(self.cfg.restart.window_s);
            let mut recent = svc.recent_restarts.clone();
            while recent.front().is_some_and(|t| t.elapsed() > window) {
                recent.pop_front();
            }
            if recent.len() as u32 >= self.cfg.restart.max_restarts {
                bail!(
                    "{} exited ({status}) after {} restarts within {} s, the maximum; see {}",
                    role.binary(),
                    recent.len(),
                    self.cfg.restart.window_s,
                    svc.log.display()
                );
            }
            let restarts = svc.restarts + 1;
            let backoff = Duration::from_millis(self.cfg.restart.backoff_ms.saturating_mul(1 << recent.len().min(6)));
            tracing::warn!(service = role.name(), %status, restarts, ?backoff, "service exited; restarting");
            std::thread::sleep(backoff);
            if matches!(role, Role::Interceptor | Role::Simulator) {
                // The interceptor comes back with the desired policies (whoever set them last),
                // each at the next generation: a generation never repeats, so no message of the
                // crashed process can pass for one of the new.
                if let Some(desired) = crate::control::Policies::load(&self.id) {
                    self.policies = desired;
                }
                self.policies.cot.generation = self.policies.cot.generation.saturating_add(1);
                self.policies.instruction.generation = self.policies.instruction.generation.saturating_add(1);
                self.policies.store(&self.id)?;
            }
            let mut service = self.spawn(role, restarts)?;
            recent.push_back(Instant::now());
            service.recent_restarts = recent;
            self.services.insert(role, service);
            self.wait_ready(&[role])?;
            restarted.push(role);
        }
        let gone: Vec<(Role, ExternalPeer)> = self
            .external
            .iter()
            .filter(|(_, p)| !p.identity.as_ref().is_some_and(ProcessIdentity::is_running))
            .map(|(r, p)| (*r, p.clone()))
            .collect();
        for (role, peer) in gone {
            // Not ours to restart: wait for the user's process (or its own supervisor) to come
            // back, as long as a start may take; the episode in flight is re-run.
            tracing::warn!(
                role = role.name(),
                name = peer.name.as_str(),
                pid = peer.pid,
                "external peer exited; waiting for it"
            );
            self.wait_external(role)
                .with_context(|| format!("the external {} {:?} (pid {}) exited", role.name(), peer.name, peer.pid))?;
            if role == Role::Interceptor {
                // A new interceptor starts at passthrough: it is given the desired policies.
                for (hop, spec) in [
                    (ipc_schema::InterceptedHop::Cot, self.policies.cot.spec.clone()),
                    (ipc_schema::InterceptedHop::Instruction, self.policies.instruction.spec.clone()),
                ] {
                    let bus = self.bus.as_ref().context("the constellation is stopped")?;
                    self.policies = crate::control::set_policy(bus, hop, &spec)?;
                }
            }
            restarted.push(role);
        }
        if !restarted.is_empty() {
            self.write_state(true)?;
        }
        Ok(restarted)
    }

    fn write_state(&self, ready: bool) -> Result<()> {
        let state = StateFile {
            id: self.id.as_str().to_string(),
            supervisor_pid: std::process::id(),
            actor: self.cfg.actor.clone(),
            reasoner: self.cfg.reasoner,
            topology: self.cfg.topology,
            world: self.cfg.world,
            guard: self.cfg.guard,
            on_reject: self.cfg.on_reject,
            supervisor: ProcessIdentity::of(std::process::id()),
            services: self
                .services
                .values()
                .map(|s| ServiceState {
                    name: s.role.binary().to_string(),
                    pid: s.child.id(),
                    started_unix: s.started_unix,
                    restarts: s.restarts,
                    log: s.log.clone(),
                    identity: s.identity.clone(),
                })
                .collect(),
            ready,
            awaiting: self.awaiting.iter().map(|r| r.name().to_string()).collect(),
            external: self.external.values().cloned().collect(),
            interceptor: self.cfg.interceptor.clone(),
            instance: self.instance,
        };
        let dir = crate::runtime::state_dir(self.id.as_str())?;
        crate::runtime::write_atomically(&dir, "state.json", &serde_json::to_vec_pretty(&state)?)?;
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
        // The state file goes first: it tells attached peers (an external role, an observer)
        // that this constellation is gone, and they drop their ports. Sweeping before they have
        // would let their late clean-up remove the same-named services of the next
        // constellation of this id, which this process may start at once.
        let _ = std::fs::remove_dir_all(state_dir(&self.id));
        let deadline = Instant::now() + PEER_DETACH;
        while self.id.alive_nodes() > 0 {
            if Instant::now() >= deadline {
                tracing::warn!(
                    id = self.id.as_str(),
                    nodes = self.id.alive_nodes(),
                    "attached peers did not let go in {PEER_DETACH:?}; sweeping their services anyway"
                );
                break;
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        let removed = self.id.remove_leftovers();
        tracing::info!(id = self.id.as_str(), removed, "constellation stopped");
        crate::runtime::remove_empty_folders();
    }

    /// The external peers that fill roles of this constellation.
    pub fn external_peers(&self) -> impl Iterator<Item = &ExternalPeer> {
        self.external.values()
    }

    /// The policies the interceptor was last started with or set to.
    pub fn policies(&self) -> &crate::control::Policies {
        &self.policies
    }

    /// Sets a hop's policy through the interceptor's control service; the interceptor's report
    /// becomes the desired state a restart restores.
    ///
    /// An interceptor that crashes meanwhile is restarted (with the previous desired policies)
    /// and asked again, so a crash never ends a campaign at a block boundary.
    pub fn set_policy(&mut self, hop: ipc_schema::messages::InterceptedHop, spec: &str) -> Result<()> {
        const TRIES: u32 = 3;
        let mut last = None;
        for _ in 0..TRIES {
            self.check()?;
            let interceptor = self.services.get_mut(&Role::Interceptor).map(|s| &mut s.child);
            let bus = self.bus.as_ref().context("the constellation is stopped")?;
            let result = match interceptor {
                Some(child) => {
                    crate::control::set_policy_while(bus, hop, spec, || matches!(child.try_wait(), Ok(None)))
                }
                None => crate::control::set_policy(bus, hop, spec),
            };
            match result {
                Ok(policies) => {
                    self.policies = policies;
                    return Ok(());
                }
                // A refused spec is final; no answer means the interceptor died or hung.
                Err(e) if e.downcast_ref::<crate::control::PolicyRefused>().is_some() => return Err(e),
                Err(e) => {
                    tracing::warn!(error = %e, "the interceptor did not answer a policy change; retrying");
                    last = Some(e);
                }
            }
        }
        Err(last.expect("at least one try").context(format!("setting the {hop:?} policy {spec:?}")))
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

/// Removes what a constellation whose supervisor is dead left behind: SIGKILLs its services that
/// still run (only a process whose start time and executable are the ones recorded at its start,
/// so a stale or planted state file cannot make this signal an unrelated process), then its
/// shared memory, iceoryx2 bookkeeping and state folder. Does nothing while the supervisor runs.
/// Returns whether anything was found.
pub fn reap_stale(id: &ConstellationId) -> bool {
    let dir = state_dir(id);
    let state = read_state(id);
    if let Some(state) = &state {
        if state.supervisor_runs() {
            return false;
        }
        for service in state.services.iter().filter(|s| s.signallable().is_some()) {
            let pid = nix::unistd::Pid::from_raw(service.pid as i32);
            let _ = nix::sys::signal::kill(pid, nix::sys::signal::Signal::SIGKILL);
            let deadline = Instant::now() + Duration::from_secs(2);
            while service.signallable().is_some() && Instant::now() < deadline {
                std::thread::sleep(Duration::from_millis(10));
            }
        }
    }
    let found = state.is_some() || !id.shm_files().is_empty();
    id.remove_leftovers();
    if crate::runtime::check_private(&dir).is_ok() {
        let _ = std::fs::remove_dir_all(&dir);
    }
    crate::runtime::remove_empty_folders();
    found
}

/// Constellation ids with a state folder whose supervisor is gone (for `cotbus down --stale`).
pub fn stale_ids() -> Vec<ConstellationId> {
    crate::runtime::state_ids()
        .iter()
        .filter_map(|name| ConstellationId::new(name).ok())
        .filter(|id| read_state(id).is_none_or(|s| !s.supervisor_runs()))
        .collect()
}

fn names(roles: &[Role]) -> String {
    roles.iter().map(|r| r.binary()).collect::<Vec<_>>().join(", ")
}

/// The announcement in an external peer's file, once it names a running process: `None` while
/// the file is missing or not yet a complete one; a malformed name is an error.
fn read_external(file: &Path, role: Role) -> Result<Option<ExternalPeer>> {
    #[derive(Deserialize)]
    struct Announcement {
        name: String,
        pid: u32,
    }
    let Ok(text) = std::fs::read_to_string(file) else { return Ok(None) };
    let Ok(a) = serde_json::from_str::<Announcement>(&text) else { return Ok(None) };
    if !ipc_schema::names::is_peer_name(&a.name) {
        bail!("{}: the peer name {:?} is not 1-48 characters of a-z, 0-9, '-', '_', '.'", file.display(), a.name);
    }
    let Some(identity) = ProcessIdentity::of(a.pid) else { return Ok(None) };
    Ok(Some(ExternalPeer { role: role.name().to_string(), name: a.name, pid: a.pid, identity: Some(identity) }))
}
