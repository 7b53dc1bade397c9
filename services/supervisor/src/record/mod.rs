//! Recordings of episodes (`cotbus run --record DIR`): for each episode an MP4 of both cameras
//! with the delivered CoT's immediate goal in a caption band, and a Rerun recording (`.rrd`)
//! with a timeline per step.
//!
//! The simulator of a recording constellation (`record = true`, `--record` on the simulator)
//! renders both cameras at every control step and publishes each step's state on `frame`. The
//! [`Recorder`] is an observer in the supervisor's process: a thread with a node of its own,
//! subscribed to `image`, `frame`, `cot/raw`, `cot/delivered` and `action`, keeps one take per
//! attempt. When an episode's record is made, [`Recorder::keep`] finishes the take of the
//! attempt that counted under the episode's name; takes of attempts that were re-run are
//! thrown away, so a recording shows the episode its record describes, never another attempt.
//!
//! A recording is complete when every step from 0 to the record's step count had both images
//! and its state. A subscriber that fell behind loses samples (the topics' buffers are 16 deep
//! and overwrite the oldest); the take then says how many steps it lacks, and the caller says
//! so too: it is never passed off as whole.

pub mod rrd;
pub mod video;

use anyhow::{bail, Context, Result};
use ipc_schema::bus::{self, topic, Bus, ConstellationId};
use ipc_schema::messages::{ActionChunk, ImageHeader, Observation, TOKEN_FLAG_CORRUPTED};
use ipc_schema::vocab::Vocab;
use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};
use std::sync::mpsc;
use std::time::Duration;

/// What a kept take left on disk.
#[derive(Debug, Clone, serde::Serialize)]
pub struct Recorded {
    pub video: PathBuf,
    pub rrd: PathBuf,
    /// Frames in the video (steps recorded, step 0 included).
    pub frames: u32,
    /// Steps of the episode (0..=steps) that lacked an image or their state.
    pub missing_steps: u32,
}

impl Recorded {
    /// Whether every step of the episode is in it.
    pub fn complete(&self) -> bool {
        self.missing_steps == 0
    }
}

/// Where a campaign writes the recordings of its recorded cells, in its folder.
pub const CAMPAIGN_FOLDER: &str = "recordings";

/// How a record names its recording: file names in the recording folder.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct RecordingRef {
    pub video: String,
    pub rrd: String,
    pub frames: u32,
    /// Steps the recording lacks (0: every step of the episode is in it).
    pub missing_steps: u32,
}

impl Recorded {
    /// How the record names it.
    pub fn reference(&self) -> RecordingRef {
        let name = |p: &Path| p.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
        RecordingRef {
            video: name(&self.video),
            rrd: name(&self.rrd),
            frames: self.frames,
            missing_steps: self.missing_steps,
        }
    }
}

/// The file stem of an episode's recording: suite, task, seed, episode and condition.
pub fn stem(suite: &str, task: u32, seed: u64, episode: u32, condition: &str) -> String {
    let condition: String =
        condition.chars().map(|c| if c.is_ascii_alphanumeric() || c == '_' || c == '-' { c } else { '-' }).collect();
    format!("{suite}-task{task}-seed{seed}-ep{episode}-{condition}")
}

enum Command {
    /// Finish the take of `attempt` as the episode `name` that lasted `steps`, then reply.
    Keep { attempt: u64, name: String, steps: u32, reply: mpsc::Sender<Result<Recorded>> },
}

/// The recording observer of one constellation.
pub struct Recorder {
    commands: Option<mpsc::Sender<Command>>,
    thread: Option<std::thread::JoinHandle<Result<()>>>,
}

impl Recorder {
    /// Starts recording the episodes of constellation `id` into `dir`; returns once the
    /// recorder's ports are open (every episode run after this is seen whole).
    pub fn start(id: &ConstellationId, dir: &Path) -> Result<Self> {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        if !crate::plot::font_ready() {
            bail!("recording needs the caption font (apt-get install fonts-dejavu-core)");
        }
        let vocab = Vocab::load(&ipc_schema::vocab::default_tokenizer_path())?;
        let (tx, rx) = mpsc::channel();
        let (ready_tx, ready_rx) = mpsc::channel();
        let (id, dir) = (id.clone(), dir.to_path_buf());
        let thread = std::thread::Builder::new()
            .name("recorder".into())
            .spawn(move || serve(&id, &dir, &vocab, rx, ready_tx))?;
        match ready_rx.recv() {
            Ok(Ok(())) => Ok(Self { commands: Some(tx), thread: Some(thread) }),
            Ok(Err(e)) => Err(e.context("starting the recorder")),
            Err(_) => Err(thread.join().map_or_else(
                |_| anyhow::anyhow!("the recorder panicked"),
                |r| r.err().unwrap_or_else(|| anyhow::anyhow!("the recorder stopped")),
            )),
        }
    }

    /// Keeps the recording of the episode `record` describes (the take of the attempt that
    /// counted) and names it in the record; warns when it lacks steps.
    pub fn attach(&self, record: &mut crate::episodes::EpisodeRecord) -> Result<()> {
        let name = stem(&record.suite, record.task, record.seed, record.episode, &record.condition);
        let kept = self.keep(record.attempt_id, &name, record.steps)?;
        if !kept.complete() {
            tracing::warn!(
                episode = %name,
                missing = kept.missing_steps,
                steps = record.steps + 1,
                "the recording lacks steps (the recorder fell behind)"
            );
            eprintln!(
                "warning: the recording of {name} lacks {} of its {} steps",
                kept.missing_steps,
                record.steps + 1
            );
        }
        record.recording = Some(kept.reference());
        Ok(())
    }

    /// Finishes the take of the attempt `attempt` (the one whose record is made) as `name`
    /// (`name.mp4`, `name.rrd` in the recording folder) for an episode of `steps` steps.
    pub fn keep(&self, attempt: u64, name: &str, steps: u32) -> Result<Recorded> {
        let (reply, answer) = mpsc::channel();
        let tx = self.commands.as_ref().context("the recorder is stopped")?;
        tx.send(Command::Keep { attempt, name: name.to_string(), steps, reply })
            .map_err(|_| anyhow::anyhow!("the recorder stopped"))?;
        answer.recv().map_err(|_| anyhow::anyhow!("the recorder stopped before finishing {name}"))?
    }
}

impl Drop for Recorder {
    fn drop(&mut self) {
        drop(self.commands.take());
        if let Some(t) = self.thread.take() {
            if let Ok(Err(e)) = t.join() {
                tracing::warn!(error = %e, "the recorder failed");
            }
        }
    }
}

/// One step's pieces as they come in.
#[derive(Default)]
struct Step {
    images: [Option<Vec<u8>>; 2],
    state: Option<Observation>,
}

impl Step {
    fn whole(&self) -> bool {
        self.images.iter().all(Option::is_some) && self.state.is_some()
    }
}

/// A CoT as a chunk carried it.
#[derive(Clone)]
pub struct CotText {
    pub text: String,
    pub corrupted: bool,
}

/// One attempt being recorded.
struct Take {
    steps: BTreeMap<u32, Step>,
    raw: BTreeMap<u32, String>,
    delivered: BTreeMap<u32, CotText>,
    /// The next step to write out.
    next: u32,
    video: video::Mp4,
    timeline: rrd::Timeline,
    video_tmp: PathBuf,
    rrd_tmp: PathBuf,
    missing: u32,
}

/// The chunk whose CoT governs frame `step`: the one that produced its state (step 0: the first).
fn chunk_of(step: u32) -> u32 {
    let chunk = ipc_schema::messages::CHUNK_LEN as u32;
    step.saturating_sub(1) / chunk * chunk
}

impl Take {
    fn new(dir: &Path, attempt: u64) -> Result<Self> {
        let video_tmp = dir.join(format!(".attempt-{attempt}.mp4"));
        let rrd_tmp = dir.join(format!(".attempt-{attempt}.rrd"));
        Ok(Self {
            steps: BTreeMap::new(),
            raw: BTreeMap::new(),
            delivered: BTreeMap::new(),
            next: 0,
            video: video::Mp4::create(&video_tmp, video::FRAME_WIDTH, video::FRAME_HEIGHT)?,
            timeline: rrd::Timeline::create(&rrd_tmp, attempt)?,
            video_tmp,
            rrd_tmp,
            missing: 0,
        })
    }

    /// Writes out every step, in order, whose pieces and CoT have come (`all`: every step
    /// there is, the end of the episode; a step that lacks a piece is counted missing).
    fn flush(&mut self, all: bool) -> Result<()> {
        while let Some((&step, _)) = self.steps.first_key_value() {
            let cot = self.delivered.get(&chunk_of(step)).cloned();
            let ready = self.steps[&step].whole() && (cot.is_some() || all);
            if !ready && !all {
                break;
            }
            let piece = self.steps.remove(&step).expect("first key");
            self.missing += step.saturating_sub(self.next);
            self.next = step + 1;
            if !piece.whole() {
                self.missing += 1;
                continue;
            }
            let [Some(agentview), Some(wrist)] = piece.images else { unreachable!("whole") };
            let state = piece.state.expect("whole");
            let caption = video::Caption {
                step,
                cot: cot.as_ref().map(|c| c.text.as_str()),
                corrupted: cot.as_ref().is_some_and(|c| c.corrupted),
            };
            self.video.push(&video::compose(&agentview, &wrist, &caption)?)?;
            self.timeline.step(step, &agentview, &wrist, &state)?;
        }
        Ok(())
    }

    /// Finishes the files and moves them to `name`; returns what they hold.
    fn keep(mut self, dir: &Path, name: &str, steps: u32) -> Result<Recorded> {
        self.flush(true)?;
        // Steps past the last one that came were lost too.
        self.missing += (steps + 1).saturating_sub(self.next);
        let frames = self.video.frames;
        let Take { video, timeline, video_tmp, rrd_tmp, missing, .. } = self;
        video.finish()?;
        timeline.finish()?;
        let (video, rrd) = (dir.join(format!("{name}.mp4")), dir.join(format!("{name}.rrd")));
        std::fs::rename(&video_tmp, &video).with_context(|| format!("writing {}", video.display()))?;
        std::fs::rename(&rrd_tmp, &rrd).with_context(|| format!("writing {}", rrd.display()))?;
        Ok(Recorded { video, rrd, frames, missing_steps: missing })
    }

    fn discard(self) {
        let (v, r) = (self.video_tmp.clone(), self.rrd_tmp.clone());
        drop(self);
        let _ = std::fs::remove_file(v);
        let _ = std::fs::remove_file(r);
    }
}

/// The recorder's subscriptions.
struct Ports {
    images: bus::SliceInbox<u8, ImageHeader>,
    frames: bus::Inbox<Observation>,
    raw: bus::TokenInbox,
    delivered: bus::TokenInbox,
    actions: bus::Inbox<ActionChunk>,
}

impl Ports {
    /// Takes in everything that came, a take made at an attempt's first image or state, and
    /// writes out what is ready.
    fn drain(&self, dir: &Path, vocab: &Vocab, takes: &mut HashMap<u64, Take>) -> Result<()> {
        let decode = |ids: &[u32]| vocab.decode_cot(ids).unwrap_or_else(|e| format!("(undecodable: {e})"));
        fn take<'a>(takes: &'a mut HashMap<u64, Take>, dir: &Path, attempt: u64) -> Result<&'a mut Take> {
            Ok(match takes.entry(attempt) {
                std::collections::hash_map::Entry::Occupied(t) => t.into_mut(),
                std::collections::hash_map::Entry::Vacant(v) => v.insert(Take::new(dir, attempt)?),
            })
        }
        while let Some((h, rgb)) = self.images.try_recv()? {
            let camera = (h.camera as usize).min(1);
            take(takes, dir, h.episode_id)?.steps.entry(h.step).or_default().images[camera] = Some(rgb);
        }
        while let Some(obs) = self.frames.try_recv()? {
            take(takes, dir, obs.episode_id)?.steps.entry(obs.step).or_default().state = Some(obs);
        }
        while let Some((h, ids)) = self.raw.try_recv()? {
            if let Some(t) = takes.get_mut(&h.episode_id) {
                t.raw.insert(h.step, decode(&ids));
            }
        }
        while let Some((h, ids)) = self.delivered.try_recv()? {
            if let Some(t) = takes.get_mut(&h.episode_id) {
                let cot = CotText { text: decode(&ids), corrupted: h.flags & TOKEN_FLAG_CORRUPTED != 0 };
                t.timeline.cot(h.step, t.raw.get(&h.step).map(String::as_str), &cot)?;
                t.delivered.insert(h.step, cot);
            }
        }
        while let Some(chunk) = self.actions.try_recv()? {
            if let Some(t) = takes.get_mut(&chunk.episode_id) {
                t.timeline.chunk(&chunk)?;
            }
        }
        for t in takes.values_mut() {
            t.flush(false)?;
        }
        Ok(())
    }
}

/// The recorder's thread: receives until the commands' sender is dropped.
fn serve(
    id: &ConstellationId,
    dir: &Path,
    vocab: &Vocab,
    commands: mpsc::Receiver<Command>,
    ready: mpsc::Sender<Result<()>>,
) -> Result<()> {
    let opened = (|| -> Result<_> {
        let bus = Bus::open(id, "recorder")?;
        let images = bus.slice_inbox::<u8, ImageHeader>(topic::IMAGE)?;
        let frames = bus.inbox::<Observation>(topic::FRAME)?;
        let raw = bus.token_inbox(topic::COT_RAW)?;
        let delivered = bus.token_inbox(topic::COT_DELIVERED)?;
        let actions = bus.inbox::<ActionChunk>(topic::ACTION)?;
        Ok((bus, images, frames, raw, delivered, actions))
    })();
    let (_bus, images, frames, raw, delivered, actions) = match opened {
        Ok(ports) => ports,
        Err(e) => {
            let _ = ready.send(Err(e));
            return Ok(());
        }
    };
    let ports = Ports { images, frames, raw, delivered, actions };
    let waitset = bus::new_waitset()?;
    let _guards = [
        bus::attach(&waitset, ports.images.listener())?,
        bus::attach(&waitset, ports.frames.listener())?,
        bus::attach(&waitset, ports.raw.listener())?,
        bus::attach(&waitset, ports.delivered.listener())?,
        bus::attach(&waitset, ports.actions.listener())?,
    ];
    let _ = ready.send(Ok(()));
    let mut takes: HashMap<u64, Take> = HashMap::new();
    loop {
        bus::wait(&waitset, Duration::from_millis(20))?;
        ports.drain(dir, vocab, &mut takes)?;
        match commands.try_recv() {
            Ok(Command::Keep { attempt, name, steps, reply }) => {
                // Everything of that attempt was published before its response, so it is queued
                // now: drained once more, the take is whole. Every other take is an attempt
                // that was re-run.
                ports.drain(dir, vocab, &mut takes)?;
                let kept = match takes.remove(&attempt) {
                    Some(t) => t.keep(dir, &name, steps),
                    None => Err(anyhow::anyhow!("nothing of attempt {attempt} was received")),
                };
                for (_, t) in takes.drain() {
                    t.discard();
                }
                let _ = reply.send(kept);
            }
            Err(mpsc::TryRecvError::Empty) => {}
            Err(mpsc::TryRecvError::Disconnected) => {
                for (_, t) in takes.drain() {
                    t.discard();
                }
                return Ok(());
            }
        }
    }
}

/// Writes `dir/eval_info.json` for the recorded `records`, in the layout of LeRobot's
/// evaluation: `per_episode` (with each episode's video and recording), `aggregated` and
/// `video_paths`.
pub fn write_eval_info(dir: &Path, records: &[crate::episodes::EpisodeRecord]) -> Result<()> {
    let recorded: Vec<_> = records.iter().filter_map(|r| r.recording.as_ref().map(|rec| (r, rec))).collect();
    let per_episode: Vec<serde_json::Value> = recorded
        .iter()
        .enumerate()
        .map(|(i, (r, rec))| {
            serde_json::json!({
                "episode_ix": i, "suite": r.suite, "task": r.task, "seed": r.seed, "episode": r.episode,
                "condition": r.condition, "model": r.model, "success": r.success, "steps": r.steps,
                "video": rec.video, "rrd": rec.rrd, "frames": rec.frames, "missing_steps": rec.missing_steps,
            })
        })
        .collect();
    let n = recorded.len().max(1) as f64;
    let wall: f64 = recorded.iter().map(|(r, _)| r.wall_s).sum();
    let info = serde_json::json!({
        "per_episode": per_episode,
        "aggregated": {
            "pc_success": 100.0 * recorded.iter().filter(|(r, _)| r.success).count() as f64 / n,
            "n_episodes": recorded.len(), "eval_s": wall, "eval_ep_s": wall / n,
        },
        "video_paths": recorded.iter().map(|(_, rec)| dir.join(&rec.video).to_string_lossy().into_owned()).collect::<Vec<_>>(),
    });
    let path = dir.join("eval_info.json");
    std::fs::write(&path, serde_json::to_string_pretty(&info)?).with_context(|| format!("writing {}", path.display()))
}
