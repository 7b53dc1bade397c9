//! LIBERO's suites and tasks, read from `assets/libero_tasks.json` (the exact instruction strings,
//! scene contents and goals that evaluation loops use).

use ipc_schema::entity::{self, EntityId};
use ipc_schema::names::UnknownName;
use serde::Deserialize;
use std::sync::OnceLock;

/// One of LIBERO's four suites.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Suite {
    Spatial = 0,
    Object = 1,
    Goal = 2,
    Long = 3,
}

impl Suite {
    /// All suites, by wire index.
    pub const ALL: [Suite; 4] = [Suite::Spatial, Suite::Object, Suite::Goal, Suite::Long];

    /// The name users type (`--suite object`).
    pub fn name(self) -> &'static str {
        match self {
            Suite::Spatial => "spatial",
            Suite::Object => "object",
            Suite::Goal => "goal",
            Suite::Long => "long",
        }
    }

    /// The key of the suite in libero_tasks.json.
    pub fn json_key(self) -> &'static str {
        match self {
            Suite::Spatial => "libero_spatial",
            Suite::Object => "libero_object",
            Suite::Goal => "libero_goal",
            Suite::Long => "libero_10",
        }
    }

    /// The names users type, by wire index.
    pub const NAMES: [&'static str; 4] = ["spatial", "object", "goal", "long"];

    /// Parses a suite name (`spatial`, `object`, `goal`, `long`, or LIBERO's `libero_*` keys),
    /// case-insensitively.
    pub fn parse(s: &str) -> Option<Suite> {
        let s = s.trim().to_ascii_lowercase();
        Suite::ALL.into_iter().find(|x| x.name() == s || x.json_key() == s || (s == "libero_long" && *x == Suite::Long))
    }

    /// Decodes the wire index.
    pub fn from_wire(v: u32) -> Option<Suite> {
        Suite::ALL.get(v as usize).copied()
    }

    /// LIBERO's step budget per episode (policy steps, the settle steps not counted).
    pub fn max_steps(self) -> u32 {
        match self {
            Suite::Spatial => 220,
            Suite::Object => 280,
            Suite::Goal => 300,
            Suite::Long => 520,
        }
    }
}

impl std::fmt::Display for Suite {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl std::str::FromStr for Suite {
    type Err = UnknownName;
    fn from_str(s: &str) -> Result<Self, UnknownName> {
        Suite::parse(s).ok_or_else(|| UnknownName::new("suite", s, &Suite::NAMES))
    }
}

impl serde::Serialize for Suite {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.serialize_str(self.name())
    }
}

impl<'de> serde::Deserialize<'de> for Suite {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        String::deserialize(d)?.parse().map_err(serde::de::Error::custom)
    }
}

/// What a `--suite` argument selects: one suite, or `all` of them.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Suites {
    All,
    One(Suite),
}

impl Suites {
    /// The suites selected, by wire index.
    pub fn to_vec(self) -> Vec<Suite> {
        match self {
            Suites::All => Suite::ALL.to_vec(),
            Suites::One(s) => vec![s],
        }
    }
}

impl std::str::FromStr for Suites {
    type Err = UnknownName;
    fn from_str(s: &str) -> Result<Self, UnknownName> {
        if s.trim().eq_ignore_ascii_case("all") {
            return Ok(Suites::All);
        }
        Suite::parse(s)
            .map(Suites::One)
            .ok_or_else(|| UnknownName::new("suite", s, &["spatial", "object", "goal", "long", "all"]))
    }
}

impl std::fmt::Display for Suites {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Suites::All => f.write_str("all"),
            Suites::One(s) => s.fmt(f),
        }
    }
}

/// One scene item of a task: its instance name (`alphabet_soup_1`) and entity type.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SceneItem {
    pub instance: String,
    pub entity: EntityId,
    /// 0 for `_1`, 1 for `_2`.
    pub instance_index: u32,
}

/// One goal predicate, on instance names, as written in the task's BDDL goal.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum GoalPredicate {
    On(String, String),
    In(String, String),
    Open(String),
    Close(String),
    TurnOn(String),
}

/// One LIBERO task.
#[derive(Debug, Clone)]
pub struct Task {
    pub suite: Suite,
    pub index: u32,
    /// LIBERO's name of the task (`pick_up_the_ketchup_and_place_it_in_the_basket`).
    pub name: String,
    /// The instruction string evaluation loops send to the policy.
    pub instruction: String,
    pub objects: Vec<SceneItem>,
    pub fixtures: Vec<SceneItem>,
    /// Conjunction of predicates.
    pub goal: Vec<GoalPredicate>,
}

/// Errors of reading task definitions.
#[derive(Debug, thiserror::Error)]
pub enum TaskError {
    #[error("task file {file}: {message}")]
    Parse { file: String, message: String },
    #[error("unknown suite {0:?}: use spatial, object, goal or long")]
    UnknownSuite(String),
    #[error("suite {suite} has no task {task} (tasks are 0-9)")]
    UnknownTask { suite: Suite, task: u32 },
}

#[derive(Deserialize)]
struct RawTask {
    idx: u32,
    name: String,
    instruction: String,
    fixtures: Vec<String>,
    objects: Vec<String>,
    goal: String,
}

/// Parses a task file in the format of libero_tasks.json; `file` names it in errors.
pub fn parse_tasks(json: &str, file: &str) -> Result<Vec<Task>, TaskError> {
    let perr = |message: String| TaskError::Parse { file: file.to_string(), message };
    let raw: std::collections::BTreeMap<String, Vec<RawTask>> =
        serde_json::from_str(json).map_err(|e| perr(e.to_string()))?;
    let mut tasks = Vec::new();
    for suite in Suite::ALL {
        let Some(list) = raw.get(suite.json_key()) else {
            continue;
        };
        for t in list {
            let items = |decls: &[String]| -> Result<Vec<SceneItem>, TaskError> {
                let mut out = Vec::new();
                for d in decls {
                    let (instance, ty) = d
                        .split_once(" - ")
                        .ok_or_else(|| perr(format!("{} task {}: malformed declaration {d:?}", suite, t.idx)))?;
                    if ty.ends_with("table") || ty == "floor" {
                        continue; // support surfaces are part of every scene, not entities
                    }
                    let entity = entity::by_key(ty)
                        .ok_or_else(|| perr(format!("{} task {}: unknown entity type {ty:?}", suite, t.idx)))?;
                    // One declaration may name several instances: "plate_1 plate_2 - plate".
                    for instance in instance.split_whitespace() {
                        let instance_index = instance
                            .rsplit('_')
                            .next()
                            .and_then(|n| n.parse::<u32>().ok())
                            .map_or(0, |n| n.saturating_sub(1));
                        out.push(SceneItem { instance: instance.to_string(), entity, instance_index });
                    }
                }
                Ok(out)
            };
            tasks.push(Task {
                suite,
                index: t.idx,
                name: t.name.clone(),
                instruction: t.instruction.clone(),
                objects: items(&t.objects)?,
                fixtures: items(&t.fixtures)?,
                goal: parse_goal(&t.goal).map_err(|m| perr(format!("{} task {}: {m}", suite, t.idx)))?,
            });
        }
    }
    Ok(tasks)
}

/// A task's goal that is not a conjunction of known predicates.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum GoalError {
    #[error("goal {0:?} is not an (And ...) conjunction")]
    NotAConjunction(String),
    #[error("unknown predicate ({0})")]
    UnknownPredicate(String),
    #[error("goal {0:?} is empty")]
    Empty(String),
}

/// Parses `(And (In a b) (Open c))`.
fn parse_goal(goal: &str) -> Result<Vec<GoalPredicate>, GoalError> {
    let inner = goal
        .trim()
        .strip_prefix("(And")
        .and_then(|s| s.strip_suffix(')'))
        .ok_or_else(|| GoalError::NotAConjunction(goal.to_string()))?;
    let mut preds = Vec::new();
    for part in inner.split('(').map(str::trim).filter(|p| !p.is_empty()) {
        let body = part.trim_end_matches(')').trim();
        let words: Vec<&str> = body.split_whitespace().collect();
        let p = match words.as_slice() {
            ["On", a, b] => GoalPredicate::On(a.to_string(), b.to_string()),
            ["In", a, b] => GoalPredicate::In(a.to_string(), b.to_string()),
            ["Open", a] => GoalPredicate::Open(a.to_string()),
            ["Close", a] => GoalPredicate::Close(a.to_string()),
            ["Turnon", a] | ["TurnOn", a] => GoalPredicate::TurnOn(a.to_string()),
            _ => return Err(GoalError::UnknownPredicate(body.to_string())),
        };
        preds.push(p);
    }
    if preds.is_empty() {
        return Err(GoalError::Empty(goal.to_string()));
    }
    Ok(preds)
}

/// The 40 shipped tasks.
pub fn all_tasks() -> &'static [Task] {
    static TASKS: OnceLock<Vec<Task>> = OnceLock::new();
    TASKS.get_or_init(|| {
        // The shipped file is checked by a test, so a parse failure here is a build defect.
        parse_tasks(include_str!("../../assets/libero_tasks.json"), "assets/libero_tasks.json")
            .expect("shipped libero_tasks.json parses")
    })
}

/// The task `index` of `suite`.
pub fn task(suite: Suite, index: u32) -> Result<&'static Task, TaskError> {
    all_tasks()
        .iter()
        .find(|t| t.suite == suite && t.index == index)
        .ok_or(TaskError::UnknownTask { suite, task: index })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_shipped_file_has_40_tasks_with_goals() {
        let tasks = all_tasks();
        assert_eq!(tasks.len(), 40);
        for suite in Suite::ALL {
            assert_eq!(tasks.iter().filter(|t| t.suite == suite).count(), 10);
        }
        let t = task(Suite::Object, 0).unwrap();
        assert_eq!(t.instruction, "pick up the alphabet soup and place it in the basket");
        assert_eq!(t.goal, vec![GoalPredicate::In("alphabet_soup_1".into(), "basket_1_contain_region".into())]);
        assert_eq!(t.objects.len(), 7);
        let long8 = task(Suite::Long, 8).unwrap();
        assert_eq!(long8.goal.len(), 3);
        // "moka_pot_1 moka_pot_2 - moka_pot" declares two instances.
        let pots: Vec<(&str, u32)> = long8.objects.iter().map(|o| (o.instance.as_str(), o.instance_index)).collect();
        assert_eq!(pots, [("moka_pot_1", 0), ("moka_pot_2", 1)]);
        assert_eq!(task(Suite::Spatial, 0).unwrap().objects.len(), 5);
    }

    #[test]
    fn names_and_indices_parse() {
        assert_eq!(Suite::parse("Object"), Some(Suite::Object));
        assert_eq!(Suite::parse("libero_10"), Some(Suite::Long));
        assert_eq!(Suite::parse("kitchen"), None);
        let e = "kitchen".parse::<Suite>().unwrap_err().to_string();
        assert_eq!(e, "unknown suite \"kitchen\"; known: spatial, object, goal, long");
        assert_eq!("ALL".parse::<Suites>().unwrap().to_vec(), Suite::ALL.to_vec());
        assert_eq!("goal".parse::<Suites>().unwrap(), Suites::One(Suite::Goal));
        assert_eq!(serde_json::from_str::<Suite>("\"libero_10\"").unwrap(), Suite::Long);
        assert!(matches!(task(Suite::Goal, 10), Err(TaskError::UnknownTask { .. })));
        assert_eq!(Suite::Long.max_steps(), 520);
    }

    #[test]
    fn a_malformed_task_file_names_the_file_and_the_problem() {
        let err = parse_tasks("{\"libero_object\": [ {\"idx\": 0 ", "my_tasks.json").unwrap_err().to_string();
        assert!(err.contains("my_tasks.json"), "{err}");
        let bad_goal = r#"{"libero_object": [{"idx": 0, "name": "x", "instruction": "x", "fixtures": [], "objects": ["milk_1 - milk"], "goal": "(Or (In milk_1 b))"}]}"#;
        let err = parse_tasks(bad_goal, "g.json").unwrap_err().to_string();
        assert!(err.contains("g.json") && err.contains("conjunction"), "{err}");
        let bad_entity = r#"{"libero_object": [{"idx": 0, "name": "x", "instruction": "x", "fixtures": [], "objects": ["car_1 - car"], "goal": "(And (In car_1 b))"}]}"#;
        let err = parse_tasks(bad_entity, "e.json").unwrap_err().to_string();
        assert!(err.contains("unknown entity type \"car\""), "{err}");
    }
}
