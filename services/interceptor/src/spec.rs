//! Policy specs as users write them: a name (`entity_swap`), a short form
//! (`random_tokens:fraction=0.5,seed=7`) or a JSON object (`{"name": "entity_swap", "seed": 3}`).

use std::collections::BTreeMap;

/// A parsed policy spec: a name and its parameters (the seed among them).
#[derive(Debug, Clone, PartialEq)]
pub struct PolicySpec {
    pub name: String,
    pub seed: u64,
    pub params: BTreeMap<String, f64>,
    /// Parameters whose value is a file path (one of [`PATH_PARAMETERS`]), kept as written.
    pub paths: BTreeMap<String, String>,
}

/// The parameters whose value is a path, not a number (`instr_paraphrase:table=FILE.json`).
pub const PATH_PARAMETERS: &[&str] = &["table"];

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
        Self { name: name.to_string(), seed: 0, params: BTreeMap::new(), paths: BTreeMap::new() }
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
                    serde_json::Value::String(path) if PATH_PARAMETERS.contains(&k.as_str()) => path.clone(),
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
            } else if PATH_PARAMETERS.contains(&k.as_str()) {
                // The short form separates parameters by ',' and '=': a path holding either
                // could not be written back as the same spec.
                if v.is_empty() || v.contains([',', '=', '{', '}']) || v.chars().any(char::is_control) {
                    return Err(SpecError::BadParameter {
                        policy: name.clone(),
                        problem: format!(
                            "{k}={v:?}: a path must be non-empty, without ',', '=', braces or control characters"
                        ),
                    });
                }
                spec.paths.insert(k, v);
            } else {
                let x = v.parse::<f64>().ok().filter(|x| x.is_finite()).ok_or_else(|| SpecError::BadParameter {
                    policy: name.clone(),
                    problem: format!("parameter {k}={v:?} is not a finite number"),
                })?;
                spec.params.insert(k, x);
            }
        }
        let canonical = spec.to_short();
        if canonical.len() > MAX_CANONICAL_SPEC_LEN {
            return Err(malformed(format!(
                "its canonical form is {} bytes, over the maximum of {MAX_CANONICAL_SPEC_LEN}",
                canonical.len()
            )));
        }
        Ok(spec)
    }

    /// The canonical short form (`name:k=v,seed=s`, parameters in name order, each number in
    /// its shortest form that parses back to the same value), which [`PolicySpec::parse`] reads
    /// back to an equal spec.
    pub fn to_short(&self) -> String {
        let mut named: BTreeMap<&str, String> =
            self.params.iter().map(|(k, v)| (k.as_str(), canonical_number(*v))).collect();
        named.extend(self.paths.iter().map(|(k, v)| (k.as_str(), v.clone())));
        let mut parts: Vec<String> = named.iter().map(|(k, v)| format!("{k}={v}")).collect();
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

/// Longest canonical spec the interceptor accepts: two of them with their generations and
/// failure counts fit a control reply (`CONTROL_TEXT_LEN`, 496 bytes), so every accepted policy
/// can be read back.
pub const MAX_CANONICAL_SPEC_LEN: usize = 160;

/// A number as the canonical form writes it: the plain decimal (`0.25`, `1`) when that is short,
/// else the exponent form (`1e-300`); Rust prints either as the shortest string that parses
/// back to the same `f64`.
fn canonical_number(x: f64) -> String {
    let plain = format!("{x}");
    if plain.len() <= 12 {
        plain
    } else {
        format!("{x:e}")
    }
}

impl PolicySpec {
    /// The first 8 bytes (little-endian) of the SHA-256 of the canonical short form: what every
    /// intercepted message carries, so a record can check which policy it got.
    pub fn digest(&self) -> u64 {
        use sha2::Digest;
        let hash = sha2::Sha256::digest(self.to_short().as_bytes());
        let mut first = [0u8; 8];
        first.copy_from_slice(&hash[..8]);
        u64::from_le_bytes(first)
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
    fn canonical_forms_are_short_and_round_trip_exactly() {
        let tiny = PolicySpec::parse("random_tokens:fraction=1e-300").unwrap();
        assert_eq!(tiny.to_short(), "random_tokens:fraction=1e-300");
        assert_eq!(PolicySpec::parse(&tiny.to_short()).unwrap(), tiny);
        assert_eq!(PolicySpec::parse("graded:fraction=1.0").unwrap().to_short(), "graded:fraction=1");
        assert_eq!(PolicySpec::parse("graded:fraction=0.25").unwrap().to_short(), "graded:fraction=0.25");
        for x in [0.1 + 0.2, 1e21, 123456.789e10, f64::MIN_POSITIVE, 5e-324, 0.3333333333333333] {
            let spec = PolicySpec::parse(&format!("random_tokens:fraction={x}")).unwrap();
            let back = PolicySpec::parse(&spec.to_short()).unwrap();
            assert_eq!(back.params["fraction"].to_bits(), x.to_bits(), "{}", spec.to_short());
            assert!(spec.to_short().len() < 50, "{}", spec.to_short());
        }
        let long = format!("random_tokens:{}", (0..40).map(|i| format!("p{i}=1")).collect::<Vec<_>>().join(","));
        let e = PolicySpec::parse(&long).unwrap_err().to_string();
        assert!(e.contains("canonical form") && e.contains("160"), "{e}");
        // The digest names the canonical spec: equal specs in any form share it, others differ.
        let a = PolicySpec::parse("random_tokens:seed=3,fraction=0.5").unwrap();
        let b = PolicySpec::parse(r#"{"name":"random_tokens","fraction":0.50,"seed":3}"#).unwrap();
        assert_eq!(a.digest(), b.digest());
        assert_ne!(a.digest(), PolicySpec::parse("random_tokens:fraction=0.5").unwrap().digest());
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
