//! Collecting demonstrations: scripted-expert (or DAgger-driven) rollouts on the MuJoCo world, in
//! process, one sample per chunk (the format is `cotbus_actor::dataset`).
//!
//! Initial states are drawn from indices 50 and up, so the 50 evaluation states of every task stay
//! out of the training data. With `noise` > 0 some executed chunks are perturbed (DART): the
//! rollouts visit the states a slightly wrong policy reaches, labelled with what the expert would
//! do there. With a driver (DAgger) a learned decoder executes most chunks instead of the expert,
//! so the data covers the states that decoder itself reaches, again labelled by the expert.
//! With a [`CotMix`] a share of the chunks carry the learned reasoner's CoT instead of the
//! oracle's (and the driver reads that one): at test time the actor reads the reasoner's CoT,
//! which differs from the oracle's in a fifth to a quarter of the chunks.

use cotbus_learn::dataset::{entity_ids, state_vector, DatasetError, Sample};
use cotbus_reasoner::oracle;
use cotbus_reasoner::service::{CotWriter, ReasonerError};
use cotbus_simulator::layout::INIT_STATES_PER_TASK;
use cotbus_simulator::{episode, expert, Env, Task};
use ipc_schema::messages::ACTION_YAW;
use ipc_schema::vocab::{Vocab, VocabError};
use rand::{Rng, SeedableRng};
use rand_distr::{Distribution, Normal};

/// Share of chunks perturbed in a perturbed rollout.
const PERTURBED_CHUNKS: f64 = 0.3;
/// The yaw offset's standard deviation relative to the position offsets': an action unit turns
/// the hand 0.5 rad a step but moves it 5 cm, so the same draw would spin the hand by tens of
/// degrees a chunk; at 0.3 a one-sigma draw at noise 0.15 turns it about 13 degrees per chunk,
/// which the expert's next chunk turns back where the item's shape needs it. Without any yaw
/// offset the data never shows a hand turned wrong mid-approach, and a learned actor that turns
/// too little never learns to correct it.
const YAW_NOISE_SCALE: f32 = 0.3;

/// Errors of collecting demonstrations.
#[derive(Debug, thiserror::Error)]
pub enum CollectError {
    #[error(transparent)]
    Dataset(#[from] DatasetError),
    #[error(transparent)]
    Vocab(#[from] VocabError),
    #[error(transparent)]
    Env(#[from] cotbus_simulator::env::EnvError),
    #[error("the reasoner writing the CoT: {0}")]
    Reasoner(#[from] ReasonerError),
    #[error("noise: {0}")]
    Noise(String),
}

/// What one task's rollouts gave: the samples kept, and how many rollouts succeeded (for a
/// driven collection: how well the driving decoder does on training states).
#[derive(Debug, Default)]
pub struct Collected {
    pub samples: Vec<Sample>,
    pub episodes: u32,
    pub successes: u32,
}

/// Who executes the chunks of a DAgger rollout: `decoder` (fed the stored CoT: the oracle's, or
/// the reasoner's under a [`CotMix`]), except for a share `expert_share` of chunks (drawn per
/// chunk) the expert runs.
pub struct Driver<'a> {
    pub decoder: &'a mut dyn cotbus_actor::decoder::Decoder,
    pub expert_share: f64,
}

/// Who writes the stored CoT: the learned reasoner `writer` for a share `share` of chunks (drawn
/// per chunk), the oracle for the others.
pub struct CotMix<'a> {
    pub writer: &'a CotWriter,
    pub share: f64,
}

/// Rolls out from training initial states `INIT_STATES_PER_TASK + first + k`, k in `0..inits`, of
/// `task`, and returns one sample per chunk of the successful episodes (of every episode when
/// perturbed or driven). The expert executes, unless a `driver` is given. With `noise` > 0 some
/// executed chunks' motion is offset by a Gaussian draw of that standard deviation (action
/// units, seeded by task and initial state), and its turn by a draw [`YAW_NOISE_SCALE`] as wide.
/// The labels are always the expert's; the CoT is the oracle's unless a `cot_mix` writes it.
pub fn collect_task(
    task: &Task,
    inits: u32,
    noise: f32,
    first: u32,
    vocab: &Vocab,
    mut driver: Option<Driver<'_>>,
    cot_mix: Option<&CotMix<'_>>,
) -> Result<Collected, CollectError> {
    let mut env = Env::new(task)?;
    let normal = Normal::new(0.0f32, noise.max(0.0)).map_err(|e| CollectError::Noise(e.to_string()))?;
    let instruction = vocab.encode(&task.instruction)?;
    let mut out = Collected::default();
    for k in 0..inits {
        let init = INIT_STATES_PER_TASK + first + k;
        env.reset(init);
        let mut episode_samples = Vec::new();
        let mut failure: Option<CollectError> = None;
        let seed = (task.suite as u64) << 40 | (task.index as u64) << 32 | init as u64;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let outcome = episode::run_episode(&mut env, init as u64, task.suite.max_steps(), |_, obs| {
            let actions = expert::expert_chunk(obs);
            let oracle_text = oracle::annotate(obs, &task.instruction);
            let written =
                vocab.encode_cot(&oracle_text).map_err(CollectError::from).and_then(|oracle_ids| match cot_mix {
                    Some(mix) if rng.random_bool(mix.share.clamp(0.0, 1.0)) => {
                        let ids = mix.writer.write(vocab, obs, &instruction)?;
                        Ok((vocab.decode_cot(&ids)?, ids, Some(oracle_ids)))
                    }
                    _ => Ok((oracle_text, oracle_ids, None)),
                });
            let (cot_text, cot, oracle_cot) = match written {
                Ok(written) => written,
                Err(e) => {
                    failure = Some(e);
                    return None;
                }
            };
            let mut executed = actions;
            if let Some(d) = driver.as_mut() {
                if !rng.random_bool(d.expert_share.clamp(0.0, 1.0)) {
                    executed = d.decoder.decode(&cotbus_actor::decoder::DecoderInput {
                        observation: obs,
                        instruction: &task.instruction,
                        cot: &cot_text,
                        instruction_ids: &instruction,
                        cot_ids: &cot,
                    });
                }
            }
            episode_samples.push(Sample {
                suite: task.suite.name().into(),
                task: task.index,
                init,
                step: obs.step,
                instruction: instruction.clone(),
                cot,
                oracle_cot,
                state: state_vector(obs),
                entities: entity_ids(obs),
                actions: actions.to_vec(),
            });
            // A perturbed chunk now and then: every chunk perturbed would keep the hand from
            // ever reaching grasp precision, and the rollouts would stall in the first phase.
            if noise > 0.0 && rng.random_bool(PERTURBED_CHUNKS) {
                let offset: [f32; 3] = std::array::from_fn(|_| normal.sample(&mut rng));
                let yaw_offset = YAW_NOISE_SCALE * normal.sample(&mut rng);
                for row in executed.iter_mut() {
                    for k in 0..3 {
                        row[k] = (row[k] + offset[k]).clamp(-1.0, 1.0);
                    }
                    row[ACTION_YAW] = (row[ACTION_YAW] + yaw_offset).clamp(-1.0, 1.0);
                }
            }
            Some(episode::chunk_for(obs, executed))
        });
        if let Some(e) = failure {
            return Err(e);
        }
        // Clean rollouts teach the task only when they succeed; perturbed and driven ones are kept
        // whole, since every label is what the expert does in the state reached, failed or not.
        let success = outcome.is_some_and(|o| o.success);
        out.episodes += 1;
        out.successes += u32::from(success);
        if noise > 0.0 || driver.is_some() || success {
            out.samples.extend(episode_samples);
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use cotbus_learn::dataset::{read_jsonl, write_jsonl, STATE_DIM};
    use cotbus_simulator::{suite, Suite};
    use ipc_schema::messages::{ACTION_DIM, CHUNK_LEN};
    /// A decoder that never moves, counting its calls.
    struct Frozen(usize);
    impl cotbus_actor::decoder::Decoder for Frozen {
        fn name(&self) -> &'static str {
            "frozen"
        }
        fn decode(&mut self, _: &cotbus_actor::decoder::DecoderInput<'_>) -> [[f32; ACTION_DIM]; CHUNK_LEN] {
            self.0 += 1;
            [cotbus_simulator::env::NOOP; CHUNK_LEN]
        }
    }

    /// A decoder that never moves, keeping the CoTs it was given (as ids and as text).
    #[derive(Default)]
    struct Reader(Vec<(Vec<u32>, String)>);
    impl cotbus_actor::decoder::Decoder for Reader {
        fn name(&self) -> &'static str {
            "reader"
        }
        fn decode(&mut self, input: &cotbus_actor::decoder::DecoderInput<'_>) -> [[f32; ACTION_DIM]; CHUNK_LEN] {
            self.0.push((input.cot_ids.to_vec(), input.cot.to_string()));
            [cotbus_simulator::env::NOOP; CHUNK_LEN]
        }
    }

    #[test]
    fn a_cot_mix_stores_and_feeds_the_reasoners_cot_for_its_share_of_chunks() {
        use candle_nn::{VarBuilder, VarMap};
        use cotbus_learn::reasoner::{ReasonerModel, ReasonerModelConfig};
        let vocab = Vocab::load_default().unwrap();
        let sp = vocab.special();
        let config = ReasonerModelConfig {
            n_layers: 1,
            d_model: 16,
            n_heads: 2,
            ..ReasonerModelConfig::small(vocab.size() as usize, sp.think, sp.think_end)
        };
        let varmap = VarMap::new();
        let vb = VarBuilder::from_varmap(&varmap, candle_core::DType::F32, &candle_core::Device::Cpu);
        // Untrained, it writes something other than the oracle's CoT.
        let writer = CotWriter::Model(Box::new(ReasonerModel::new(config, vb).unwrap().fast().unwrap()));
        let task = suite::task(Suite::Spatial, 0).unwrap();
        let oracle_share = |share: f64| {
            let mut reader = Reader::default();
            let driver = Driver { decoder: &mut reader, expert_share: 0.0 };
            let mix = CotMix { writer: &writer, share };
            let samples = collect_task(task, 1, 0.0, 0, &vocab, Some(driver), Some(&mix)).unwrap().samples;
            // The driver read the CoT stored with each chunk, as ids and as their text.
            assert_eq!(reader.0.len(), samples.len());
            for ((ids, text), s) in reader.0.iter().zip(&samples) {
                assert_eq!(ids, &s.cot);
                assert_eq!(text, &vocab.decode_cot(&s.cot).unwrap());
            }
            // The hand never moved, so the oracle wrote one CoT over and over: the first step's.
            let mut env = Env::new(task).unwrap();
            env.reset(INIT_STATES_PER_TASK);
            let oracle = vocab.encode_cot(&oracle::annotate(&env.observation(1, 220), &task.instruction)).unwrap();
            // Where the reasoner wrote the CoT, the oracle's is kept beside it.
            assert!(samples.iter().all(|s| s.oracle_cot.as_ref().is_none_or(|o| o == &oracle)));
            assert!(samples.iter().all(|s| s.oracle_cot.is_some() || s.cot == oracle));
            samples.iter().filter(|s| s.cot == oracle).count() as f64 / samples.len() as f64
        };
        assert_eq!(oracle_share(0.0), 1.0);
        assert_eq!(oracle_share(1.0), 0.0);
        let half = oracle_share(0.5);
        assert!(half > 0.2 && half < 0.8, "share 0.5 gave {half} oracle CoTs");
    }

    #[test]
    fn a_driven_rollout_is_kept_whole_with_the_experts_labels() {
        let vocab = Vocab::load_default().unwrap();
        let task = suite::task(Suite::Object, 2).unwrap();
        let mut frozen = Frozen(0);
        let got = collect_task(task, 1, 0.0, 0, &vocab, Some(Driver { decoder: &mut frozen, expert_share: 0.0 }), None)
            .unwrap();
        // The frozen driver executed every chunk, so the episode ran to its end and failed; it is
        // kept anyway, every chunk labelled with the expert's (moving) actions.
        assert_eq!((got.episodes, got.successes), (1, 0));
        let max_chunks = task.suite.max_steps().div_ceil(CHUNK_LEN as u32) as usize;
        assert_eq!(got.samples.len(), max_chunks);
        assert_eq!(frozen.0, max_chunks);
        assert!(got.samples.iter().all(|s| s.actions.iter().any(|r| r[..3].iter().any(|&v| v != 0.0))));
        // With the expert executing every chunk the same state succeeds.
        let expert =
            collect_task(task, 1, 0.0, 0, &vocab, Some(Driver { decoder: &mut frozen, expert_share: 1.0 }), None);
        assert_eq!(expert.unwrap().successes, 1);
        assert_eq!(frozen.0, max_chunks, "the expert drove; the decoder was not asked");
    }

    #[test]
    fn perturbed_rollouts_turn_the_hand_as_well_as_move_it() {
        // LIBERO-Spatial's bowls are round, so the clean expert never turns the hand there: any
        // hand yaw beyond contact wobble (a few thousandths) in the states reached comes from the
        // perturbation (feature 6 is sin 2y).
        let vocab = Vocab::load_default().unwrap();
        let task = suite::task(Suite::Spatial, 0).unwrap();
        let max_turn = |noise| {
            let samples = collect_task(task, 2, noise, 0, &vocab, None, None).unwrap().samples;
            samples.iter().map(|s| s.state[6].abs()).fold(0.0f32, f32::max)
        };
        let clean = max_turn(0.0);
        assert!(clean < 0.01, "the clean expert turned the hand: {clean}");
        let perturbed = max_turn(0.15);
        assert!(perturbed > 0.05, "perturbed rollouts never turned the hand: {perturbed}");
    }

    #[test]
    fn collected_chunks_round_trip_and_use_training_states_only() {
        let vocab = Vocab::load_default().unwrap();
        let samples =
            collect_task(suite::task(Suite::Goal, 7).unwrap(), 2, 0.0, 0, &vocab, None, None).unwrap().samples;
        assert!(!samples.is_empty());
        assert!(samples.iter().all(|s| s.init >= INIT_STATES_PER_TASK && s.state.len() == STATE_DIM));
        assert_eq!(samples[0].cot[0], vocab.special().think);
        let dir = std::env::temp_dir().join(format!("cotbus-ds-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("demos.jsonl");
        write_jsonl(&path, &samples).unwrap();
        assert_eq!(read_jsonl(&path).unwrap(), samples);
        // A truncated line is refused with its line number.
        let text = std::fs::read_to_string(&path).unwrap();
        std::fs::write(&path, &text[..text.len() / 2]).unwrap();
        let err = read_jsonl(&path).unwrap_err().to_string();
        assert!(err.contains("demos.jsonl line"), "{err}");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
