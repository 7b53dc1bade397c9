//! `cotbus schema`: the wire of a constellation, described from the source, for peers in other
//! languages (the Python package checks its message layouts against it at import).

use anyhow::Result;
use ipc_schema::schema::{schema, Pattern};

/// `cotbus schema`.
#[derive(clap::Args)]
pub struct Args {
    /// Print the whole description as JSON (message layouts, services, QoS, config) instead of
    /// the summary.
    #[arg(long)]
    pub json: bool,
}

pub fn run(args: &Args) -> Result<()> {
    let s = schema();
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
