//! Where a learned actor fails: runs it in-process (fed the oracle's CoT, or with REASONER=model
//! the learned reasoner's from `$COTBUS_ASSETS/models`) on the first INITS
//! evaluation states of the given tasks and prints, per episode, the subgoal and phase it ended
//! in, and per phase how far its chunks are from the expert's (mean squared error of the six
//! motion columns, share of rows whose gripper command differs). VERBOSE=1 prints every chunk's
//! first row beside the expert's; VERBOSE=2 adds both chunks' turn and gripper columns. With REASONER=model
//! and VERBOSE, every CoT that differs from the oracle's is printed beside it.
//!
//!     cargo run --release -p cotbus-actor --example diagnose -- assets/models reasoning object 0,4 3
use cotbus_actor::decoder::{decoder_from, DecoderInput};
use cotbus_reasoner::oracle;
use cotbus_reasoner::service::CotWriter;
use cotbus_simulator::{episode, expert, suite, Env, Suite};
use ipc_schema::messages::{Observation, ACTION_DIM, ACTION_GRIPPER, CHUNK_LEN};
use ipc_schema::vocab::Vocab;
use std::collections::BTreeMap;

fn phase(obs: &Observation) -> String {
    let Some(view) = expert::ObsScene::new(obs) else { return "?".into() };
    let plan = expert::plan(&view);
    let Some((k, (sg, _))) = plan.iter().enumerate().find(|(_, (_, d))| !d) else { return "done".into() };
    let name = match sg {
        expert::Subgoal::PickPlace { item, .. } => {
            let Some(it) = expert::item_state(obs, *item) else { return "?".into() };
            let h = obs.eef_pos.map(|v| v as f64);
            let dxy = ((it.pos[0] - h[0]).powi(2) + (it.pos[1] - h[1]).powi(2)).sqrt();
            if expert::holds_slot(obs, *item) {
                "carry".to_string()
            } else if expert::gripper_closed(obs) {
                "closed-empty".to_string()
            } else if dxy > 0.02 {
                "approach".to_string()
            } else {
                "descend".to_string()
            }
        }
        expert::Subgoal::OpenDrawer { .. } => "open-drawer".into(),
        expert::Subgoal::CloseDrawer { .. } => "close-drawer".into(),
        expert::Subgoal::TurnKnob { .. } => "knob".into(),
        expert::Subgoal::CloseDoor { .. } => "door".into(),
        expert::Subgoal::Push { .. } => "push".into(),
    };
    format!("{k}:{name}")
}

fn main() -> anyhow::Result<()> {
    use anyhow::Context;
    let args: Vec<String> = std::env::args().collect();
    anyhow::ensure!(args.len() == 6, "usage: diagnose MODELS_DIR ACTOR SUITE TASKS(0,1,..) INITS");
    let models = std::path::PathBuf::from(&args[1]);
    let mut dec = decoder_from(args[2].parse()?, &models)?;
    let suite: Suite = args[3].parse()?;
    let tasks = args[4].split(',').map(str::parse).collect::<Result<Vec<u32>, _>>().context("TASKS")?;
    let inits: u32 = args[5].parse().context("INITS")?;
    let vocab = Vocab::load_default()?;
    let verbose = std::env::var_os("VERBOSE").is_some();
    let turns = std::env::var("VERBOSE").as_deref() == Ok("2");
    let reasoner = std::env::var("REASONER").unwrap_or_else(|_| "oracle".into());
    let writer = CotWriter::load(reasoner.parse()?)?;
    let mut cot_differs = (0usize, 0usize);
    let mut err_by_phase: BTreeMap<String, (f64, f64, usize)> = BTreeMap::new();
    let mut ends: BTreeMap<String, usize> = BTreeMap::new();
    let (mut n, mut ok) = (0, 0);
    for &t in &tasks {
        let task = suite::task(suite, t)?;
        let mut env = Env::new(task)?;
        let instr = vocab.encode(&task.instruction)?;
        for init in 0..inits {
            env.reset(init);
            let mut last = String::new();
            let out = episode::run_episode(&mut env, init as u64, suite.max_steps(), |_, obs| {
                let cot = writer.write(&vocab, obs, &instr).ok()?;
                let cot_text = vocab.decode_cot(&cot).ok()?;
                let oracle_text = oracle::annotate(obs, &task.instruction);
                cot_differs.1 += 1;
                if cot_text != oracle_text {
                    cot_differs.0 += 1;
                    if verbose {
                        println!("  step {:3} CoT   {cot_text}\n           oracle {oracle_text}", obs.step);
                    }
                }
                let a = dec.decode(&DecoderInput {
                    observation: obs,
                    instruction: &task.instruction,
                    cot: &cot_text,
                    instruction_ids: &instr,
                    cot_ids: &cot,
                });
                let e = expert::expert_chunk(obs);
                let p = phase(obs);
                let mut motion = 0.0;
                let mut grip = 0.0;
                for (ra, re) in a.iter().zip(&e) {
                    for c in 0..ACTION_GRIPPER {
                        motion += ((ra[c] - re[c]) as f64).powi(2);
                    }
                    grip += f64::from(u8::from((ra[ACTION_GRIPPER] > 0.0) != (re[ACTION_GRIPPER] > 0.0)));
                }
                let s = err_by_phase.entry(p.clone()).or_default();
                s.0 += motion / (CHUNK_LEN * ACTION_GRIPPER) as f64;
                s.1 += grip / CHUNK_LEN as f64;
                s.2 += 1;
                if verbose {
                    let h = obs.eef_pos;
                    println!(
                        "  step {:3} {p:>16} hand [{:.3} {:.3} {:.3}] yaw {:5.2} grip {:.3} | actor r0 {:?} | expert r0 {:?}",
                        obs.step,
                        h[0],
                        h[1],
                        h[2],
                        cotbus_simulator::rotation::yaw_of(cotbus_simulator::rotation::quat_from_axis_angle(
                            obs.eef_axis_angle.map(f64::from)
                        )),
                        obs.gripper[0] + obs.gripper[1],
                        a[0].map(|v| (v * 100.0).round() / 100.0),
                        e[0].map(|v| (v * 100.0).round() / 100.0)
                    );
                    if turns {
                        let col = |c: &[[f32; ACTION_DIM]; CHUNK_LEN], k: usize| c.iter().map(|r| (r[k] * 100.0).round() / 100.0).collect::<Vec<_>>();
                        println!("      actor dyaw {:?}\n     expert dyaw {:?}", col(&a, 5), col(&e, 5));
                        println!(
                            "      actor grip {:?}\n     expert grip {:?}",
                            col(&a, ACTION_GRIPPER),
                            col(&e, ACTION_GRIPPER)
                        );
                    }
                }
                last = p;
                Some(episode::chunk_for(obs, a))
            })
            .context("the episode was abandoned")?;
            n += 1;
            ok += usize::from(out.success);
            if !out.success {
                *ends.entry(last.clone()).or_default() += 1;
            }
            println!("task {t} init {init}: {} steps {} last {last}", out.success, out.steps);
        }
    }
    println!("success {ok}/{n}");
    println!("CoTs ({reasoner}) differing from the oracle's: {} of {}", cot_differs.0, cot_differs.1);
    println!("failures end in: {ends:?}");
    for (p, (m, g, c)) in &err_by_phase {
        println!("{p:>18}: chunks {c:5} motion mse {:.4} gripper wrong {:.3}", m / *c as f64, g / *c as f64);
    }
    Ok(())
}
