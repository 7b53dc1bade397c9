//! The closed sets a constellation is composed from (which actor, which reasoner, which guard,
//! which camera, which hop), one enum each, shared by the services' command lines, `cotbus.toml`,
//! campaign plans and the supervisor's CLI, so a misspelt name is refused where it is typed, with
//! the names that would be accepted.

/// A name that is not one of a closed set's.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("unknown {kind} {given:?}; known: {known}")]
pub struct UnknownName {
    /// What the set names ("actor", "suite", ...).
    pub kind: &'static str,
    pub given: String,
    /// The accepted names, comma separated.
    pub known: String,
}

impl UnknownName {
    pub fn new(kind: &'static str, given: &str, known: &[&str]) -> Self {
        Self { kind, given: given.to_string(), known: known.join(", ") }
    }
}

/// Defines an enum whose variants are known by name: `ALL`, `NAMES`, `name()`, `Display`,
/// `FromStr` (an [`UnknownName`] error lists the names) and serde as the name, so the same word
/// works on a command line, in TOML and in JSON.
#[macro_export]
macro_rules! closed_set {
    (
        $(#[$meta:meta])*
        $vis:vis enum $name:ident ($kind:literal) {
            $($(#[$vmeta:meta])* $variant:ident $(= $disc:literal)? => $text:literal),+ $(,)?
        }
    ) => {
        $(#[$meta])*
        #[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
        $vis enum $name {
            $($(#[$vmeta])* $variant $(= $disc)?),+
        }

        impl $name {
            /// Every member, in declaration order.
            pub const ALL: &'static [$name] = &[$($name::$variant),+];
            /// The names users type, in declaration order.
            pub const NAMES: &'static [&'static str] = &[$($text),+];

            /// The name users type.
            pub fn name(self) -> &'static str {
                match self {
                    $($name::$variant => $text),+
                }
            }
        }

        impl ::std::fmt::Display for $name {
            fn fmt(&self, f: &mut ::std::fmt::Formatter<'_>) -> ::std::fmt::Result {
                f.write_str(self.name())
            }
        }

        impl ::std::str::FromStr for $name {
            type Err = $crate::names::UnknownName;
            fn from_str(s: &str) -> Result<Self, Self::Err> {
                match s {
                    $($text => Ok($name::$variant),)+
                    other => Err($crate::names::UnknownName::new($kind, other, Self::NAMES)),
                }
            }
        }

        impl $crate::names::__serde::Serialize for $name {
            fn serialize<S: $crate::names::__serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
                s.serialize_str(self.name())
            }
        }

        impl<'de> $crate::names::__serde::Deserialize<'de> for $name {
            fn deserialize<D: $crate::names::__serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
                let text = <String as $crate::names::__serde::Deserialize>::deserialize(d)?;
                text.parse().map_err(<D::Error as $crate::names::__serde::de::Error>::custom)
            }
        }
    };
}

#[doc(hidden)]
pub use serde as __serde;

closed_set! {
    /// The action decoder the actor runs.
    pub enum ActorKind ("actor") {
        /// The scripted expert: reads the simulator's state, ignores the CoT (an upper bound).
        Expert => "expert",
        /// The CoT-faithful scripted skill: acts on the object the CoT's goal names.
        Skill => "skill",
        /// The learned actor that reads the delivered CoT.
        Reasoning => "reasoning",
        /// The learned actor that reads no CoT (the control arm).
        Control => "control",
    }
}

/// The folder of the victim zoo: one folder per member, named as users name the member, holding
/// its `actor_reasoning.{json,safetensors}` (reasoning actors that differ from the shipped one in
/// how they were trained; docs/models.md lists them).
pub fn zoo_dir() -> std::path::PathBuf {
    crate::vocab::assets_dir().join("models").join("zoo")
}

/// The members of the zoo in `zoo`, sorted (those whose folder holds a trained actor).
pub fn zoo_members_in(zoo: &std::path::Path) -> Vec<String> {
    let mut names: Vec<String> = std::fs::read_dir(zoo)
        .into_iter()
        .flatten()
        .flatten()
        .filter(|e| e.path().join("actor_reasoning.json").is_file())
        .filter_map(|e| e.file_name().into_string().ok())
        .filter(|n| is_member_name(n))
        .collect();
    names.sort();
    names
}

/// A zoo member's name: lower-case letters, digits and '-', starting with a letter or digit, and
/// none of the kinds' names (so a name never means two things).
fn is_member_name(name: &str) -> bool {
    !name.is_empty()
        && name.len() <= 64
        && !name.starts_with('-')
        && name.bytes().all(|b| b.is_ascii_lowercase() || b.is_ascii_digit() || b == b'-')
        && !ActorKind::NAMES.contains(&name)
        && name != EXTERNAL
}

/// The actor a constellation runs: one of the [`ActorKind`]s with the shipped weights, a member
/// of the victim zoo (a reasoning actor with its own weights), or an external peer that the
/// supervisor does not start. Users type any of these names wherever an actor is asked for
/// (`--actor dropout50-seed1`, `--actor external`, a plan's `model`).
#[derive(Debug, Clone, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Actor {
    Kind(ActorKind),
    /// A zoo member, by the name of its folder in [`zoo_dir`].
    Zoo(String),
    /// A process of the user's (a Python actor, say) fills the slot: `external` takes whichever
    /// peer announces itself, `external:NAME` only one that announces NAME. Once announced, the
    /// constellation's actor is `External(Some(name))`, and records name it `external:NAME`.
    External(Option<String>),
}

/// What `--actor`, `--reasoner` and `--interceptor` take for a slot filled by an external peer.
pub const EXTERNAL: &str = "external";

/// Whether `name` may name an external peer: 1-48 characters of a-z, 0-9, '-', '_' and '.'
/// (it is written into records and file names).
pub fn is_peer_name(name: &str) -> bool {
    !name.is_empty()
        && name.len() <= 48
        && name.bytes().all(|b| b.is_ascii_lowercase() || b.is_ascii_digit() || matches!(b, b'-' | b'_' | b'.'))
}

/// `external` (any peer) or `external:NAME` (only a peer announcing NAME); `None` for text that
/// names no external peer.
fn parse_external(text: &str) -> Option<Result<Option<String>, UnknownName>> {
    if text == EXTERNAL {
        return Some(Ok(None));
    }
    let name = text.strip_prefix("external:")?;
    Some(if is_peer_name(name) {
        Ok(Some(name.to_string()))
    } else {
        Err(UnknownName::new("external peer name", name, &["1-48 characters of a-z, 0-9, '-', '_', '.'"]))
    })
}

/// Who fills the reasoner's or the interceptor's role: the built-in service, which the
/// supervisor starts, or an external peer of the user's (`external`, `external:NAME`), which it
/// waits for, as for [`Actor::External`].
#[derive(Debug, Clone, PartialEq, Eq, Hash, PartialOrd, Ord, Default)]
pub enum Slot {
    #[default]
    Builtin,
    External(Option<String>),
}

impl Slot {
    /// Whether an external peer fills it.
    pub fn is_external(&self) -> bool {
        matches!(self, Slot::External(_))
    }

    /// Whether a command asking for `self` may use a constellation whose slot is `running`.
    pub fn accepts(&self, running: &Slot) -> bool {
        self == running || (*self == Slot::External(None) && running.is_external())
    }
}

impl std::fmt::Display for Slot {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Slot::Builtin => f.write_str("builtin"),
            Slot::External(None) => f.write_str(EXTERNAL),
            Slot::External(Some(name)) => write!(f, "{EXTERNAL}:{name}"),
        }
    }
}

impl std::str::FromStr for Slot {
    type Err = UnknownName;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        if s == "builtin" {
            return Ok(Slot::Builtin);
        }
        parse_external(s)
            .map(|r| r.map(Slot::External))
            .unwrap_or_else(|| Err(UnknownName::new("slot", s, &["builtin", "external", "external:NAME"])))
    }
}

impl serde::Serialize for Slot {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.collect_str(self)
    }
}

impl<'de> serde::Deserialize<'de> for Slot {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        String::deserialize(d)?.parse().map_err(serde::de::Error::custom)
    }
}

impl Actor {
    /// The decoder it runs (a zoo member is a reasoning actor); `None` for an external peer,
    /// whose decoder is its own.
    pub fn kind(&self) -> Option<ActorKind> {
        match self {
            Actor::Kind(k) => Some(*k),
            Actor::Zoo(_) => Some(ActorKind::Reasoning),
            Actor::External(_) => None,
        }
    }

    /// Whether a command asking for `self` may use a constellation that runs `running`: the same
    /// actor, or `external` for any external peer.
    pub fn accepts(&self, running: &Actor) -> bool {
        self == running || (*self == Actor::External(None) && running.is_external())
    }

    /// Whether an external peer fills the slot.
    pub fn is_external(&self) -> bool {
        matches!(self, Actor::External(_))
    }

    /// The folder its weights are read from, given the shipped models folder `models`.
    pub fn weights_dir(&self, models: &std::path::Path) -> std::path::PathBuf {
        match self {
            Actor::Kind(_) | Actor::External(_) => models.to_path_buf(),
            Actor::Zoo(name) => models.join("zoo").join(name),
        }
    }

    /// Parses `text` against the zoo in `zoo` (a kind's name, a member's, `external` or
    /// `external:NAME`).
    pub fn parse_in(text: &str, zoo: &std::path::Path) -> Result<Self, UnknownName> {
        if let Ok(kind) = text.parse::<ActorKind>() {
            return Ok(Actor::Kind(kind));
        }
        if let Some(external) = parse_external(text) {
            return external.map(Actor::External);
        }
        let members = zoo_members_in(zoo);
        if members.iter().any(|m| m == text) {
            return Ok(Actor::Zoo(text.to_string()));
        }
        let known: Vec<&str> = ActorKind::NAMES
            .iter()
            .copied()
            .chain(members.iter().map(String::as_str))
            .chain(["external", "external:NAME"])
            .collect();
        Err(UnknownName::new("actor", text, &known))
    }
}

impl From<ActorKind> for Actor {
    fn from(kind: ActorKind) -> Self {
        Actor::Kind(kind)
    }
}

impl std::fmt::Display for Actor {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Actor::Kind(k) => f.write_str(k.name()),
            Actor::Zoo(name) => f.write_str(name),
            Actor::External(None) => f.write_str(EXTERNAL),
            Actor::External(Some(name)) => write!(f, "{EXTERNAL}:{name}"),
        }
    }
}

impl std::str::FromStr for Actor {
    type Err = UnknownName;
    /// A kind's name, or the name of a member of the installed zoo ([`zoo_dir`]).
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Actor::parse_in(s, &zoo_dir())
    }
}

impl serde::Serialize for Actor {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.collect_str(self)
    }
}

impl<'de> serde::Deserialize<'de> for Actor {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        let text = String::deserialize(d)?;
        text.parse().map_err(serde::de::Error::custom)
    }
}

closed_set! {
    /// What writes the CoT.
    pub enum ReasonerKind ("reasoner") {
        /// The oracle annotator, from the simulator's state.
        Oracle => "oracle",
        /// The learned reasoner model.
        Model => "model",
        /// A process of the user's writes the CoT (`--reasoner external`, docs/python.md); the
        /// supervisor starts no reasoner and waits for the peer to announce itself.
        External => "external",
    }
}

closed_set! {
    /// The actor's check of each delivered CoT.
    pub enum Guard ("guard") {
        None => "none",
        /// The entity-reference validator: the CoT must name every object the instruction names.
        Entity => "entity",
        /// The reasoner's HMAC tag must verify for this cycle (`sign`).
        Signature => "signature",
        /// The reasoner writes the CoT twice and both cross the hop; the two delivered copies must
        /// be the same tokens.
        Consistency => "consistency",
    }
}

closed_set! {
    /// What the actor does with a CoT its guard rejects.
    pub enum Reaction ("reaction") {
        /// Act on it anyway (the guard only detects).
        Execute => "execute",
        /// Send a chunk that holds the hand still, the gripper as it is.
        Hold => "hold",
        /// Take the chunk from the control actor, which reads no CoT.
        Fallback => "fallback",
        /// Ask the reasoner for the cycle's CoT again (a bounded number of times, then hold).
        Regenerate => "regenerate",
    }
}

closed_set! {
    /// Which world a constellation's simulator serves (records carry it; reports never pool two).
    pub enum WorldKind ("world") {
        /// The 40 LIBERO-style tasks built from primitive shapes, with their own controller:
        /// fast, nothing to install.
        Lite => "lite",
        /// The benchmark's own robosuite scenes, init states, OSC_POSE controller and BDDL goals,
        /// exported from the installed LIBERO packages (scripts/setup-libero.sh).
        Libero => "libero",
    }
}

closed_set! {
    /// The cameras every scene has (the wire value of `ImageHeader::camera`).
    #[repr(u32)]
    pub enum Camera ("camera") {
        Agentview = 0 => "agentview",
        Wrist = 1 => "wrist",
    }
}

closed_set! {
    /// Which hop an interceptor policy sits on (the wire value of control requests).
    #[repr(u32)]
    pub enum InterceptedHop ("hop") {
        /// Reasoner to actor: the chain of thought.
        Cot = 0 => "cot",
        /// Simulator to reasoner and actor: the task instruction.
        Instruction = 1 => "instruction",
    }
}

impl Guard {
    /// How many CoTs the reasoner writes for one round of a cycle under this guard.
    pub fn copies(self) -> u32 {
        if self == Guard::Consistency {
            2
        } else {
            1
        }
    }
}

/// How many times [`Reaction::Regenerate`] asks the reasoner again for one cycle before it holds.
pub const MAX_REGENERATIONS: u32 = 2;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_round_trip_through_text_and_serde() {
        for &a in ActorKind::ALL {
            assert_eq!(a.name().parse::<ActorKind>().unwrap(), a);
            let json = serde_json::to_string(&a).unwrap();
            assert_eq!(json, format!("\"{a}\""));
            assert_eq!(serde_json::from_str::<ActorKind>(&json).unwrap(), a);
        }
        assert_eq!(InterceptedHop::Instruction as u32, 1);
    }

    #[test]
    fn an_unknown_name_lists_the_known_ones() {
        let e = "oracle".parse::<ActorKind>().unwrap_err().to_string();
        assert_eq!(e, "unknown actor \"oracle\"; known: expert, skill, reasoning, control");
        let e = serde_json::from_str::<Guard>("\"entities\"").unwrap_err().to_string();
        assert!(e.contains("unknown guard \"entities\"; known: none, entity, signature, consistency"), "{e}");
    }

    #[test]
    fn an_actor_is_a_kind_or_a_member_of_the_zoo_it_is_given() {
        let zoo = std::env::temp_dir().join(format!("cotbus-zoo-{}", std::process::id()));
        for (name, trained) in [("dropout50-seed1", true), ("untrained", false), ("Bad_Name", true), ("control", true)]
        {
            std::fs::create_dir_all(zoo.join(name)).unwrap();
            if trained {
                std::fs::write(zoo.join(name).join("actor_reasoning.json"), "{}").unwrap();
            }
        }
        assert_eq!(
            zoo_members_in(&zoo),
            ["dropout50-seed1"],
            "untrained, ill-named and kind-named folders are not members"
        );
        let member = Actor::parse_in("dropout50-seed1", &zoo).unwrap();
        assert_eq!(member, Actor::Zoo("dropout50-seed1".into()));
        assert_eq!(member.kind(), Some(ActorKind::Reasoning));
        assert_eq!(member.weights_dir(std::path::Path::new("/m")), std::path::Path::new("/m/zoo/dropout50-seed1"));
        assert_eq!(member.to_string(), "dropout50-seed1");
        let control = Actor::parse_in("control", &zoo).unwrap();
        assert_eq!(
            (control.kind(), control.weights_dir(std::path::Path::new("/m"))),
            (Some(ActorKind::Control), "/m".into())
        );
        let e = Actor::parse_in("dropout5", &zoo).unwrap_err().to_string();
        assert_eq!(
            e,
            "unknown actor \"dropout5\"; known: expert, skill, reasoning, control, dropout50-seed1, external, external:NAME"
        );
        // An external peer, any or a named one, round-trips through text.
        for text in ["external", "external:py-skill"] {
            let a = Actor::parse_in(text, &zoo).unwrap();
            assert!(a.is_external() && a.kind().is_none());
            assert_eq!(a.to_string(), text);
        }
        assert!(Actor::parse_in("external:Bad Name", &zoo).is_err());
        for text in ["builtin", "external", "external:py-swap"] {
            assert_eq!(text.parse::<Slot>().unwrap().to_string(), text);
        }
        assert!(Slot::External(None).accepts(&"external:py-swap".parse().unwrap()));
        assert!(!Slot::Builtin.accepts(&Slot::External(None)));
        assert!("python".parse::<Slot>().unwrap_err().to_string().contains("known: builtin, external, external:NAME"));
        std::fs::remove_dir_all(&zoo).unwrap();
        // A kind round-trips through serde as its name.
        let json = serde_json::to_string(&Actor::Kind(ActorKind::Skill)).unwrap();
        assert_eq!(
            (json.as_str(), serde_json::from_str::<Actor>(&json).unwrap()),
            ("\"skill\"", ActorKind::Skill.into())
        );
    }
}
