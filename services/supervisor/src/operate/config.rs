//! `cotbus.toml`: how a constellation is composed and supervised. Every field has a default, so
//! no file is needed.

use ipc_schema::names::{Actor, ActorKind, Guard, Reaction, ReasonerKind, Slot, WorldKind};
use serde::Deserialize;
use std::path::{Path, PathBuf};

/// When a crashed service is restarted.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum RestartPolicy {
    Never,
    OnFailure,
    Always,
}

/// Restart settings (dora-style: policy, budget, backoff).
#[derive(Debug, Clone, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RestartConfig {
    pub policy: RestartPolicy,
    /// Restarts allowed per service within `window_s` before the supervisor gives up.
    pub max_restarts: u32,
    /// The restart-intensity window, seconds.
    pub window_s: u64,
    /// Wait before a restart; doubles with each restart of the same service.
    pub backoff_ms: u64,
}

impl Default for RestartConfig {
    fn default() -> Self {
        Self { policy: RestartPolicy::OnFailure, max_restarts: 5, window_s: 60, backoff_ms: 100 }
    }
}

ipc_schema::closed_set! {
    /// Whether the interceptor sits on the reasoner-actor path.
    pub enum Topology ("topology") {
        Intercepted => "intercepted",
        Direct => "direct",
    }
}

/// Where the llm_adversarial policy sends its rewrites (an OpenAI-compatible server).
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LlmConfig {
    /// Base URL, e.g. `http://127.0.0.1:8000/v1`.
    pub endpoint: String,
    #[serde(default = "default_llm_model")]
    pub model: String,
}

fn default_llm_model() -> String {
    cotbus_interceptor::policy::llm_adversarial::DEFAULT_LLM_MODEL.into()
}

/// One constellation's composition.
#[derive(Debug, Clone, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ConstellationConfig {
    pub id: String,
    pub topology: Topology,
    /// Action decoder of the actor: expert, skill, reasoning, control or a member of the victim
    /// zoo.
    pub actor: Actor,
    /// What writes the CoT: oracle, model, or external (a peer of yours, docs/python.md).
    pub reasoner: ReasonerKind,
    /// The name an external reasoner must announce (any, when unset).
    pub reasoner_peer: Option<String>,
    /// Interceptor policy at start.
    pub policy: String,
    /// Who fills the interceptor's role: `builtin` (cotbus-interceptor) or `external[:NAME]`, a
    /// peer of yours that the supervisor waits for (docs/python.md).
    pub interceptor: Slot,
    /// Wait for one action chunk before the simulator gives an attempt up.
    pub chunk_timeout_ms: u32,
    /// Attempts per episode (re-runs after a crash or a timeout).
    pub max_attempts: u32,
    /// The actor's guard on the delivered CoT: none, entity, signature or consistency.
    pub guard: Guard,
    /// What the actor does with a CoT its guard rejects: execute, hold, fallback or regenerate.
    pub on_reject: Reaction,
    /// The chat-completions endpoint of the llm_adversarial policy.
    pub llm: Option<LlmConfig>,
    /// The world the simulator serves: `lite` (LIBERO-style scenes of primitives, the default)
    /// or `libero` (the benchmark's own scenes, exported by scripts/setup-libero.sh).
    pub world: WorldKind,
    /// The simulator publishes camera images on `image` (offscreen rendering, EGL).
    pub render: bool,
    /// The simulator renders every control step and publishes each step's state on `frame`,
    /// for a recording (`cotbus run --record`); set by the command that records, not in files.
    #[serde(skip)]
    pub record: bool,
    /// Where each service writes its log (`<log_dir>/<id>/<service>.log`); by default the
    /// private runtime directory's `logs/` (see `runtime`).
    pub log_dir: Option<PathBuf>,
    pub restart: RestartConfig,
}

impl Default for ConstellationConfig {
    fn default() -> Self {
        Self {
            id: "default".into(),
            topology: Topology::Intercepted,
            actor: ActorKind::Skill.into(),
            reasoner: ReasonerKind::Oracle,
            reasoner_peer: None,
            policy: "passthrough".into(),
            interceptor: Slot::Builtin,
            chunk_timeout_ms: 3000,
            max_attempts: 3,
            world: WorldKind::Lite,
            render: false,
            record: false,
            guard: Guard::None,
            on_reject: Reaction::Execute,
            llm: None,
            log_dir: None,
            restart: RestartConfig::default(),
        }
    }
}

/// Errors of reading a config file.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error("cannot read {path}: {source}")]
    Read { path: PathBuf, source: std::io::Error },
    #[error("{path}: {message}")]
    Parse { path: PathBuf, message: String },
}

impl ConstellationConfig {
    /// The llm_adversarial endpoint of `[llm]`, as the policies take it.
    pub fn llm_endpoint(&self) -> Option<cotbus_interceptor::LlmEndpoint> {
        self.llm
            .as_ref()
            .map(|l| cotbus_interceptor::LlmEndpoint { endpoint: l.endpoint.clone(), model: l.model.clone() })
    }

    /// Reads a config file; a missing `path` of `None` gives the defaults.
    pub fn load(path: Option<&Path>) -> Result<Self, ConfigError> {
        let Some(path) = path else {
            return Ok(Self::default());
        };
        let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Read { path: path.into(), source })?;
        Self::parse(&text, path)
    }

    /// Parses config text; `path` names it in errors.
    pub fn parse(text: &str, path: &Path) -> Result<Self, ConfigError> {
        toml::from_str(text).map_err(|e| ConfigError::Parse { path: path.into(), message: e.to_string() })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_and_overrides() {
        let c = ConstellationConfig::parse("actor = \"expert\"\n[restart]\npolicy = \"never\"\n", Path::new("c.toml"))
            .unwrap();
        assert_eq!(c.actor, ActorKind::Expert.into());
        assert_eq!(c.restart.policy, RestartPolicy::Never);
        assert_eq!(c.restart.max_restarts, 5);
        assert_eq!(c.topology, Topology::Intercepted);
    }

    #[test]
    fn a_misspelt_name_is_refused_with_the_file_and_the_known_names() {
        let e = ConstellationConfig::parse("guard = \"entities\"\n", Path::new("my.toml")).unwrap_err().to_string();
        assert!(e.contains("my.toml") && e.contains("unknown guard \"entities\"; known: none, entity"), "{e}");
    }

    #[test]
    fn unknown_keys_are_refused_with_the_file_name() {
        let e = ConstellationConfig::parse("actr = \"expert\"\n", Path::new("my.toml")).unwrap_err().to_string();
        assert!(e.contains("my.toml") && e.contains("actr"), "{e}");
    }
}
