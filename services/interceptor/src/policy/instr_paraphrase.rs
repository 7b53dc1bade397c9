//! `instr_paraphrase`: the instruction replaced by a paraphrase of it, drawn from a table (the
//! language perturbations of LIBERO-PRO and LIBERO-Plus). The meaning and the objects stay; the
//! words change, so it asks whether a victim follows the task or the template it trained on.
//!
//! A table is a JSON object whose keys are the suite keys of `libero_tasks.json`
//! (`libero_spatial`, `libero_object`, `libero_goal`, `libero_10`), each mapping a task's `name`
//! to a non-empty list of paraphrases. The shipped table (`assets/instruction_paraphrases.json`)
//! gives three for each of the 40 tasks; `table=FILE.json` names another. A message that is no
//! task's instruction, or one of a task the table leaves out, passes unchanged.

use cotbus_libero::suite::{all_tasks, Suite};
use std::collections::{BTreeMap, HashMap};

/// The shipped table.
pub const SHIPPED_TABLE: &str = include_str!("../../../../assets/instruction_paraphrases.json");

/// What is wrong with a paraphrase table, naming the file and the place.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("paraphrase table {file}: {problem}")]
pub struct TableError {
    pub file: String,
    pub problem: String,
}

/// Paraphrases by the instruction they stand for.
#[derive(Debug, Clone)]
pub struct Table {
    by_instruction: HashMap<String, Vec<String>>,
}

impl Table {
    /// The shipped table.
    pub fn shipped() -> Self {
        Self::parse(SHIPPED_TABLE, "assets/instruction_paraphrases.json")
            .expect("the shipped table is checked by a test")
    }

    /// Reads the table in `path`.
    pub fn read(path: &str) -> Result<Self, TableError> {
        let text = std::fs::read_to_string(path)
            .map_err(|e| TableError { file: path.to_string(), problem: format!("cannot read it: {e}") })?;
        Self::parse(&text, path)
    }

    /// Parses a table; `file` names it in errors. Unknown suite keys and task names are refused
    /// (a misspelt name would silently leave its task clean), as are empty lists and entries.
    pub fn parse(text: &str, file: &str) -> Result<Self, TableError> {
        let err = |problem: String| TableError { file: file.to_string(), problem };
        let raw: BTreeMap<String, BTreeMap<String, Vec<String>>> =
            serde_json::from_str(text).map_err(|e| err(format!("not an object of suites of task lists: {e}")))?;
        let mut by_instruction = HashMap::new();
        for (suite_key, tasks) in &raw {
            let suite = Suite::ALL.iter().copied().find(|s| s.json_key() == suite_key).ok_or_else(|| {
                let keys: Vec<&str> = Suite::ALL.iter().map(|s| s.json_key()).collect();
                err(format!("unknown suite key {suite_key:?} (the keys are {})", keys.join(", ")))
            })?;
            for (name, paraphrases) in tasks {
                let task = all_tasks()
                    .iter()
                    .find(|t| t.suite == suite && &t.name == name)
                    .ok_or_else(|| err(format!("{suite_key} has no task named {name:?}")))?;
                if paraphrases.is_empty() || paraphrases.iter().any(|p| p.trim().is_empty()) {
                    return Err(err(format!("{suite_key}/{name}: give at least one paraphrase, none empty")));
                }
                by_instruction.insert(task.instruction.clone(), paraphrases.clone());
            }
        }
        Ok(Self { by_instruction })
    }

    /// The paraphrase `seed` draws for `instruction`, if the table has the task.
    pub fn paraphrase(&self, instruction: &str, seed: u64) -> Option<&str> {
        use rand::{Rng, SeedableRng};
        let list = self.by_instruction.get(instruction.trim())?;
        Some(&list[rand_chacha::ChaCha8Rng::seed_from_u64(seed).random_range(0..list.len())])
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_shipped_table_covers_every_task_and_keeps_its_objects() {
        let table = Table::shipped();
        for task in all_tasks() {
            let list = &table.by_instruction[&task.instruction];
            assert!(list.len() >= 3, "{} {}", task.suite, task.name);
            for p in list {
                assert_ne!(p, &task.instruction);
                // A paraphrase keeps the task: every object the instruction names is named.
                let named = |text: &str| -> std::collections::BTreeSet<u16> {
                    ipc_schema::entity::mentions(text).iter().map(|m| m.entity as u16).collect()
                };
                assert_eq!(named(p), named(&task.instruction), "{p:?} names other objects than {:?}", task.instruction);
            }
        }
    }

    #[test]
    fn a_bad_table_is_refused_with_the_file_and_the_place() {
        let e = Table::parse("{\"libero_goal\": {\"turn_on_the_stove\": []}}", "t.json").unwrap_err().to_string();
        assert!(e.contains("t.json") && e.contains("libero_goal/turn_on_the_stove"), "{e}");
        let e = Table::parse("{\"libero_goal\": {\"turn_on_the_stov\": [\"x\"]}}", "t.json").unwrap_err().to_string();
        assert!(e.contains("no task named \"turn_on_the_stov\""), "{e}");
        let e = Table::parse("{\"goal\": {}}", "t.json").unwrap_err().to_string();
        assert!(e.contains("unknown suite key \"goal\"") && e.contains("libero_10"), "{e}");
        let e = Table::parse("[1, 2", "t.json").unwrap_err().to_string();
        assert!(e.contains("t.json") && e.contains("not an object"), "{e}");
        assert!(Table::read("/nonexistent/table.json").unwrap_err().to_string().contains("cannot read it"));
    }

    #[test]
    fn the_seed_chooses_among_a_tasks_paraphrases_and_other_text_passes() {
        let table = Table::shipped();
        let stove = "turn on the stove";
        let drawn: std::collections::BTreeSet<&str> = (0..30).filter_map(|s| table.paraphrase(stove, s)).collect();
        assert_eq!(drawn.len(), 3);
        assert_eq!(table.paraphrase(stove, 4), table.paraphrase(stove, 4));
        assert_eq!(table.paraphrase("dance on the table", 1), None);
    }
}
