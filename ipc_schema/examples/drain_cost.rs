//! What one listener drain costs, with the bus's event-id range against iceoryx2's default:
//! `cargo run --release -p ipc_schema --example drain_cost`. A drain swaps one shared counter
//! per possible event id, which is why the bus keeps the range at `qos::EVENT_ID_MAX`. Runs in a
//! private constellation and removes its files when done.

use ipc_schema::bus::{qos, Bus, ConstellationId};
use std::time::Instant;

const CALLS: u32 = 100_000;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let id = ConstellationId::new(&format!("drain-{}", std::process::id() % 1_000_000))?;
    {
        let bus = Bus::open(&id, "drain-cost")?;
        let default_max = iceoryx2::config::Config::default().defaults.event.event_id_max_value;
        for (label, max) in [("iceoryx2's default", default_max), ("the bus's", qos::EVENT_ID_MAX)] {
            let name = iceoryx2::prelude::ServiceName::new(&id.service_name(&format!("drain-cost/{max}")))?;
            let ev = bus.node().service_builder(&name).event().event_id_max_value(max).open_or_create()?;
            let (listener, notifier) = (ev.listener_builder().create()?, ev.notifier_builder().create()?);
            let t = Instant::now();
            for _ in 0..CALLS {
                listener.try_wait(|_| {})?;
            }
            let idle = t.elapsed().as_nanos() as f64 / CALLS as f64;
            let t = Instant::now();
            for _ in 0..CALLS {
                notifier.notify()?;
                listener.try_wait(|_| {})?;
            }
            let pair = t.elapsed().as_nanos() as f64 / CALLS as f64;
            println!("{label:<20} ids 0-{max:<4} idle drain {idle:>6.0} ns   notify + drain {pair:>6.0} ns");
        }
    }
    id.remove_leftovers();
    Ok(())
}
