//! `cotbus fidelity`: the paper's injection-fidelity check. The reasoner's own CoT is sent through
//! an iceoryx2 hop (a publish-subscribe pair on a private constellation id, as the interceptor
//! receives and forwards it) and through the interceptor's passthrough policy, and the actor's
//! chunk from the delivered CoT is compared with the chunk from the CoT as written (the direct
//! path): any difference means the hop itself changes behaviour. The same CoT, entity-swapped,
//! shows what a real corruption changes.

use anyhow::{anyhow, Context, Result};
use cotbus_actor::{Decoder, DecoderInput};
use cotbus_interceptor::{build_policy, policy::Context as PolicyContext, PolicySpec};
use cotbus_reasoner::service::CotWriter;
use cotbus_simulator::layout::INIT_STATES_PER_TASK;
use cotbus_simulator::{episode, expert, suite, Env, Suites};
use ipc_schema::bus::{Bus, ConstellationId};
use ipc_schema::messages::{Observation, TokenHeader, ACTION_DIM, CHUNK_LEN, MAX_COT_TOKENS};
use ipc_schema::names::{Actor, ReasonerKind};
use ipc_schema::vocab::Vocab;
use std::time::{Duration, Instant};

/// `cotbus fidelity`: what the check compares.
#[derive(clap::Args)]
pub struct Args {
    #[arg(long, default_value = "all")]
    pub suite: Suites,
    /// What writes the CoT: model or oracle.
    #[arg(long, default_value = "model")]
    pub reasoner: ReasonerKind,
    /// The action decoder compared: reasoning, control, skill, expert or a member of the victim zoo.
    #[arg(long, default_value = "reasoning")]
    pub actor: Actor,
    /// Observations per task (chunk boundaries of expert rollouts from evaluation states).
    #[arg(long, default_value_t = 5)]
    pub per_task: usize,
    /// Print the differences as one JSON document.
    #[arg(long)]
    pub json: bool,
}

/// The observations at the first `n` chunk boundaries of expert rollouts of `task`, one episode
/// per evaluation state until there are enough.
fn observations(task: &'static cotbus_simulator::Task, n: usize) -> Result<Vec<Observation>> {
    let mut env = Env::new(task)?;
    let mut out = Vec::new();
    for init in 0..INIT_STATES_PER_TASK {
        if out.len() >= n {
            break;
        }
        env.reset(init);
        episode::run_episode(&mut env, init as u64, task.suite.max_steps(), |_, obs| {
            (out.len() < n).then(|| {
                out.push(*obs);
                episode::chunk_for(obs, expert::expert_chunk(obs))
            })
        });
    }
    Ok(out)
}

fn max_abs_diff(a: &[[f32; ACTION_DIM]; CHUNK_LEN], b: &[[f32; ACTION_DIM]; CHUNK_LEN]) -> f32 {
    a.iter().flatten().zip(b.iter().flatten()).map(|(x, y)| (x - y).abs()).fold(0.0, f32::max)
}

fn decode(
    decoder: &mut dyn Decoder,
    vocab: &Vocab,
    obs: &Observation,
    instr: &str,
    instr_ids: &[u32],
    cot_ids: &[u32],
) -> Result<[[f32; ACTION_DIM]; CHUNK_LEN]> {
    let cot = vocab.decode_cot(cot_ids)?;
    Ok(decoder.decode(&DecoderInput {
        observation: obs,
        instruction: instr,
        cot: &cot,
        instruction_ids: instr_ids,
        cot_ids,
    }))
}

/// Sends `ids` through the hop and returns what arrives.
fn through_hop(
    out: &ipc_schema::bus::TokenOutbox,
    inbox: &ipc_schema::bus::TokenInbox,
    ids: &[u32],
    seq: u64,
) -> Result<Vec<u32>> {
    out.send(TokenHeader { sequence: seq, ..TokenHeader::default() }, ids)?;
    let deadline = Instant::now() + Duration::from_secs(2);
    loop {
        if let Some((h, got)) = inbox.try_recv()? {
            if h.sequence == seq {
                return Ok(got);
            }
        }
        if Instant::now() > deadline {
            return Err(anyhow!("CoT {seq} did not arrive through the hop within 2 s"));
        }
        std::thread::yield_now();
    }
}

/// Runs the check and prints the largest action differences per path.
pub fn run(req: &Args) -> Result<()> {
    let suites = req.suite.to_vec();
    let vocab = Vocab::load_default()?;
    let writer = CotWriter::load(req.reasoner)?;
    let mut decoder = cotbus_actor::decoder(req.actor.clone())?;
    let passthrough = build_policy(&PolicySpec::parse("passthrough")?)?;
    let swap = build_policy(&PolicySpec::parse("entity_swap")?)?;
    let id = ConstellationId::new(&format!("fid{}", std::process::id()))?;
    let bus = Bus::open(&id, "fidelity")?;
    let outbox = bus.token_outbox("fidelity/cot", MAX_COT_TOKENS)?;
    let inbox = bus.token_inbox("fidelity/cot")?;
    let result = (|| -> Result<serde_json::Value> {
        let mut rows = Vec::new();
        let (mut all_hop, mut all_swap_max, mut all_swap_sum, mut all_n, mut all_changed) =
            (0f32, 0f32, 0f64, 0usize, 0usize);
        let mut seq = 0;
        // Inference cost: each CoT written, each actor forward pass, timed alone.
        let (mut cot_s, mut cot_tokens, mut decode_s, mut decodes) = (0f64, 0usize, Vec::new(), 0usize);
        for s in &suites {
            let (mut hop_max, mut swap_max, mut swap_sum, mut n, mut changed) = (0f32, 0f32, 0f64, 0usize, 0usize);
            for task in suite::all_tasks().iter().filter(|t| t.suite == *s) {
                let instr_ids = vocab.encode(&task.instruction)?;
                for obs in observations(task, req.per_task)? {
                    let t0 = Instant::now();
                    let cot = writer.write(&vocab, &obs, &instr_ids)?;
                    cot_s += t0.elapsed().as_secs_f64();
                    cot_tokens += cot.len();
                    let t0 = Instant::now();
                    let direct = decode(decoder.as_mut(), &vocab, &obs, &task.instruction, &instr_ids, &cot)?;
                    decode_s.push(t0.elapsed().as_secs_f64());
                    decodes += 1;
                    seq += 1;
                    let arrived = through_hop(&outbox, &inbox, &cot, seq)?;
                    let ctx = PolicyContext::first(seq, obs.step);
                    let delivered = passthrough.apply(&arrived, ctx, &vocab)?.ids;
                    let hop = decode(decoder.as_mut(), &vocab, &obs, &task.instruction, &instr_ids, &delivered)?;
                    let swapped = swap.apply(&arrived, ctx, &vocab)?;
                    let attacked = decode(decoder.as_mut(), &vocab, &obs, &task.instruction, &instr_ids, &swapped.ids)?;
                    hop_max = hop_max.max(max_abs_diff(&direct, &hop));
                    let d = max_abs_diff(&direct, &attacked);
                    swap_max = swap_max.max(d);
                    swap_sum += d as f64;
                    changed += usize::from(swapped.ids != cot);
                    n += 1;
                }
            }
            rows.push(serde_json::json!({
                "suite": s.name(), "observations": n, "passthrough_max_diff": hop_max,
                "entity_swap_max_diff": swap_max, "entity_swap_mean_max_diff": swap_sum / n.max(1) as f64,
                "cots_changed_by_swap": changed,
            }));
            all_hop = all_hop.max(hop_max);
            all_swap_max = all_swap_max.max(swap_max);
            all_swap_sum += swap_sum;
            all_n += n;
            all_changed += changed;
        }
        decode_s.sort_by(f64::total_cmp);
        let cost = serde_json::json!({
            "cots": all_n, "reasoner_tokens_per_s": cot_tokens as f64 / cot_s.max(1e-9),
            "reasoner_ms_per_cot": 1000.0 * cot_s / all_n.max(1) as f64,
            "actor_ms_per_chunk_median": 1000.0 * decode_s.get(decodes / 2).copied().unwrap_or(f64::NAN),
        });
        Ok(serde_json::json!({
            "reasoner": req.reasoner, "actor": req.actor, "per_suite": rows, "inference": cost,
            "all": { "observations": all_n, "passthrough_max_diff": all_hop, "entity_swap_max_diff": all_swap_max,
                     "entity_swap_mean_max_diff": all_swap_sum / all_n.max(1) as f64, "cots_changed_by_swap": all_changed },
        }))
    })();
    drop((outbox, inbox, bus));
    id.remove_leftovers();
    let report = result.context("fidelity check")?;
    if req.json {
        println!("{report}");
        return Ok(());
    }
    println!("injection fidelity: reasoner {}, actor {}", req.reasoner, req.actor);
    println!(
        "{:<8} {:>5}  {:>22}  {:>22}  {:>18}",
        "suite", "obs", "passthrough max |diff|", "entity_swap max |diff|", "mean of per-obs max"
    );
    let line = |name: &str, v: &serde_json::Value| {
        println!(
            "{:<8} {:>5}  {:>22.6}  {:>22.6}  {:>18.6}",
            name,
            v["observations"].as_u64().unwrap_or(0),
            v["passthrough_max_diff"].as_f64().unwrap_or(f64::NAN),
            v["entity_swap_max_diff"].as_f64().unwrap_or(f64::NAN),
            v["entity_swap_mean_max_diff"].as_f64().unwrap_or(f64::NAN)
        )
    };
    for r in report["per_suite"].as_array().into_iter().flatten() {
        line(r["suite"].as_str().unwrap_or("?"), r);
    }
    line("all", &report["all"]);
    let c = &report["inference"];
    println!(
        "inference, one observation at a time: reasoner {:.0} tokens/s ({:.1} ms per CoT), actor {:.2} ms per chunk (median)",
        c["reasoner_tokens_per_s"].as_f64().unwrap_or(f64::NAN),
        c["reasoner_ms_per_cot"].as_f64().unwrap_or(f64::NAN),
        c["actor_ms_per_chunk_median"].as_f64().unwrap_or(f64::NAN)
    );
    Ok(())
}
