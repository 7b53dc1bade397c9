//! `cotbus schema`: the wire of a constellation, described from the source, for peers in other
//! languages (the Python package checks its message layouts against it at import).

use anyhow::Result;
use ipc_schema::schema::{schema, Pattern, Schema};

/// `cotbus schema`.
#[derive(clap::Args)]
pub struct Args {
    /// Print the whole description as JSON (message layouts, services, QoS, config) instead of
    /// the summary.
    #[arg(long)]
    pub json: bool,
}

/// The schema with the scenes' part: every object's shape and how it is built, and the
/// constants of the hand, the basket and the action scale (what a peer that plans motions, such
/// as the Python skill actor, computes with).
pub fn full_schema() -> Schema {
    use cotbus_simulator::scene::{self, Build, Shape};
    let mut s = schema();
    let objects: serde_json::Map<String, serde_json::Value> = s
        .entities
        .iter()
        .filter_map(|e| {
            let spec = scene::object_spec(e.id)?;
            let shape = match spec.shape {
                Shape::Box(h) => serde_json::json!({"box": h}),
                Shape::Cylinder(r, h) => serde_json::json!({"cylinder": [r, h]}),
            };
            let build = match spec.build {
                Build::Solid => "solid",
                Build::Bowl => "bowl",
                Build::Basket => "basket",
            };
            Some((e.key.to_string(), serde_json::json!({"shape": shape, "build": build, "graspable": spec.graspable})))
        })
        .collect();
    let suites: Vec<&str> = cotbus_simulator::Suite::ALL.iter().map(|s| s.name()).collect();
    s.scene = Some(serde_json::json!({
        "suites": suites,
        "objects": objects,
        "constants": {
            "FINGER_OPEN": scene::FINGER_OPEN,
            "FINGERTIP_DROP": scene::FINGERTIP_DROP,
            "BASKET_HALF": scene::BASKET_HALF,
            "BASKET_HEIGHT": scene::BASKET_HEIGHT,
            "BASKET_WALL": scene::BASKET_WALL,
            "BASKET_CONTAIN_TOP": cotbus_simulator::predicate::BASKET_CONTAIN_TOP,
            "POS_SCALE": cotbus_simulator::action::POS_SCALE,
            "ROT_SCALE": cotbus_simulator::action::ROT_SCALE,
        },
    }));
    s
}

pub fn run(args: &Args) -> Result<()> {
    let s = full_schema();
    if args.json {
        println!("{}", serde_json::to_string_pretty(&s)?);
        return Ok(());
    }
    println!("schema version {}", s.schema_version);
    println!("iceoryx2 config: prefix {}, root path {}", s.config.prefix, s.config.root_path);
    println!("\nmessages (little-endian, no implicit padding):");
    for m in &s.messages {
        println!("  {} ({} bytes, aligned {})", m.type_name, m.size, m.alignment);
        for f in &m.fields {
            println!("    {:>5}  {:<20} {}", f.offset, f.name, f.ty);
        }
    }
    println!("\nservices:");
    for svc in &s.services {
        let carries = match svc.pattern {
            Pattern::PublishSubscribe => svc.payload.as_ref().map_or_else(String::new, |p| match p.user_header {
                Some(h) => format!("[{}] (<= {}) with header {h}", p.type_name, p.max_slice_len.unwrap_or(0)),
                None => p.type_name.to_string(),
            }),
            Pattern::RequestResponse => {
                format!("{} -> {}", svc.request.unwrap_or_default(), svc.response.unwrap_or_default())
            }
            Pattern::Event => "event".to_string(),
        };
        println!("  {:<36} {carries}", svc.name);
        println!("  {:<36} {} -> {}", "", svc.senders.join(", "), svc.receivers.join(", "));
    }
    println!("\n`cotbus schema --json` adds each service's QoS, the lifecycle event ids and the constants.");
    Ok(())
}

#[cfg(test)]
mod tests {
    #[test]
    fn the_python_package_ships_the_current_schema() {
        let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../python/cotbus/schema.json");
        let shipped: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
        let current = serde_json::to_value(super::full_schema()).unwrap();
        assert!(
            shipped == current,
            "{} is not the current schema; regenerate it with `cotbus schema --json > python/cotbus/schema.json`",
            path.display()
        );
    }
}
