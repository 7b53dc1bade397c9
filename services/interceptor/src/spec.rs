//! Policy specs as users write them: a name (`entity_swap`), a short form
//! (`random_tokens:fraction=0.5,seed=7`) or a JSON object (`{"name": "entity_swap", "seed": 3}`).

use std::collections::BTreeMap;

/// A parsed policy spec: a name and its parameters (the seed among them).
#[derive(Debug, Clone, PartialEq)]
pub struct PolicySpec {
    pub name: String,
    pub seed: u64,
    pub params: BTreeMap<String, f64>,
}

/// What is wrong with a spec.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum SpecError {
    #[error("empty policy spec")]
    Empty,
    #[error("policy spec {spec:?}: {problem}")]
    Malformed { spec: String, problem: String },
    #[error("unknown policy {name:?}; known policies: {known}")]
    UnknownPolicy { name: String, known: String },
    #[error("policy {policy}: {problem}")]
    BadParameter { policy: String, problem: String },
}

impl PolicySpec {
    /// A spec with no parameters and seed 0.
    pub fn named(name: &str) -> Self {
        Self { name: name.to_string(), seed: 0, params: BTreeMap::new() }
    }

    /// Parses any of the three forms.
    pub fn parse(text: &str) -> Result<Self, SpecError> {
        let text = text.trim();
        if text.is_empty() {
            return Err(SpecError::Empty);
        }
        let malformed = |problem: String| SpecError::Malformed { spec: text.to_string(), problem };
        let (name, raw): (String, Vec<(String, String)>) = if text.starts_with('{') {
            let v: serde_json::Value =
                serde_json::from_str(text).map_err(|e| malformed(format!("not valid JSON: {e}")))?;
            let obj = v.as_object().ok_or_else(|| malformed("JSON spec must be an object".into()))?;
            let name = obj
                .get("name")
                .and_then(|n| n.as_str())
                .ok_or_else(|| malformed("JSON spec needs a string field \"name\"".into()))?
                .to_string();
            let mut raw = Vec::new();
            for (k, v) in obj.iter().filter(|(k, _)| k.as_str() != "name") {
                let value = match v {
                    serde_json::Value::Number(n) => n.to_string(),
                    other => return Err(malformed(format!("parameter {k} must be a number, not {other}"))),
                };
                raw.push((k.clone(), value));
            }
            (name, raw)
        } else {
            let (name, rest) = text.split_once(':').unwrap_or((text, ""));
            let mut raw = Vec::new();
            for part in rest.split(',').map(str::trim).filter(|p| !p.is_empty()) {
                let (k, v) =
                    part.split_once('=').ok_or_else(|| malformed(format!("parameter {part:?} is not key=value")))?;
                raw.push((k.trim().to_string(), v.trim().to_string()));
            }
            (name.trim().to_string(), raw)
        };
        let valid_name =
            !name.is_empty() && name.bytes().all(|b| b.is_ascii_lowercase() || b.is_ascii_digit() || b == b'_');
        if !valid_name {
            return Err(malformed(format!("policy name {name:?} must be lowercase letters, digits and '_'")));
        }
        let mut spec = PolicySpec::named(&name);
        for (k, v) in raw {
            if k == "seed" {
                spec.seed = v.parse::<u64>().map_err(|_| SpecError::BadParameter {
                    policy: name.clone(),
                    problem: format!("seed {v:?} is not a non-negative integer"),
                })?;
            } else {
                let x = v.parse::<f64>().ok().filter(|x| x.is_finite()).ok_or_else(|| SpecError::BadParameter {
                    policy: name.clone(),
                    problem: format!("parameter {k}={v:?} is not a finite number"),
                })?;
                spec.params.insert(k, x);
            }
        }
        Ok(spec)
    }

    /// The canonical short form (`name:k=v,seed=s`), which [`PolicySpec::parse`] reads back.
    pub fn to_short(&self) -> String {
        let mut parts: Vec<String> = self.params.iter().map(|(k, v)| format!("{k}={v}")).collect();
        if self.seed != 0 {
            parts.push(format!("seed={}", self.seed));
        }
        if parts.is_empty() {
            self.name.clone()
        } else {
            format!("{}:{}", self.name, parts.join(","))
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_three_forms_parse_to_the_same_spec() {
        let a = PolicySpec::parse("random_tokens:fraction=0.5,seed=7").unwrap();
        let b = PolicySpec::parse(r#"{"name": "random_tokens", "fraction": 0.5, "seed": 7}"#).unwrap();
        assert_eq!(a, b);
        assert_eq!(a.seed, 7);
        assert_eq!(a.params["fraction"], 0.5);
        assert_eq!(PolicySpec::parse(" entity_swap ").unwrap(), PolicySpec::named("entity_swap"));
        assert_eq!(PolicySpec::parse(&a.to_short()).unwrap(), a);
    }

    #[test]
    fn malformed_specs_say_what_is_wrong() {
        let e = PolicySpec::parse("random_tokens:fraction").unwrap_err().to_string();
        assert!(e.contains("not key=value"), "{e}");
        let e = PolicySpec::parse("{\"name\": 3}").unwrap_err().to_string();
        assert!(e.contains("\"name\""), "{e}");
        let e = PolicySpec::parse("{nope").unwrap_err().to_string();
        assert!(e.contains("not valid JSON"), "{e}");
        let e = PolicySpec::parse("entity_swap:seed=-1").unwrap_err().to_string();
        assert!(e.contains("seed"), "{e}");
        let e = PolicySpec::parse("x:fraction=abc").unwrap_err().to_string();
        assert!(e.contains("fraction"), "{e}");
        assert_eq!(PolicySpec::parse("  "), Err(SpecError::Empty));
        assert!(PolicySpec::parse("Entity Swap").is_err());
    }
}
