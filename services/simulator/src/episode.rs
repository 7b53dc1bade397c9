//! The episode loop shared by the simulator service and in-process checks: reset, then chunk by
//! chunk ask a policy for 10 actions and execute them open-loop, checking the goal every step.

use crate::world::World;
use ipc_schema::messages::{ActionChunk, Observation, ACTION_DIM, CHUNK_LEN};

/// How one episode ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct EpisodeOutcome {
    pub success: bool,
    /// Control steps taken (settle steps excluded).
    pub steps: u32,
    pub chunks: u32,
}

/// Runs one episode from the current state of `env` (reset it first). `policy` answers each
/// observation with a chunk (it is handed the world too, to render it), or `None` to abandon the episode (a timeout, a shutdown), which makes
/// the whole call return `None`.
pub fn run_episode<W: World>(
    env: &mut W,
    episode_id: u64,
    max_steps: u32,
    policy: impl FnMut(&mut W, &Observation) -> Option<ActionChunk>,
) -> Option<EpisodeOutcome> {
    run_episode_observed(env, episode_id, max_steps, policy, |_, _| {})
}

/// [`run_episode`], with `each_step` called on the state before the first action and after
/// every action applied (what a recording shows at the control rate).
pub fn run_episode_observed<W: World>(
    env: &mut W,
    episode_id: u64,
    max_steps: u32,
    mut policy: impl FnMut(&mut W, &Observation) -> Option<ActionChunk>,
    mut each_step: impl FnMut(&mut W, &Observation),
) -> Option<EpisodeOutcome> {
    let mut chunks = 0;
    let first = env.observation(episode_id, max_steps);
    each_step(env, &first);
    if env.goal_reached() {
        return Some(EpisodeOutcome { success: true, steps: 0, chunks });
    }
    while env.step_count() < max_steps {
        let obs = env.observation(episode_id, max_steps);
        let chunk = policy(env, &obs)?;
        chunks += 1;
        for row in chunk.actions.iter().take(CHUNK_LEN) {
            env.apply(row);
            let now = env.observation(episode_id, max_steps);
            each_step(env, &now);
            if env.goal_reached() {
                return Some(EpisodeOutcome { success: true, steps: env.step_count(), chunks });
            }
            if env.step_count() >= max_steps {
                break;
            }
        }
    }
    Some(EpisodeOutcome { success: false, steps: env.step_count(), chunks })
}

/// Wraps planned rows into a chunk answering `obs`.
pub fn chunk_for(obs: &Observation, actions: [[f32; ACTION_DIM]; CHUNK_LEN]) -> ActionChunk {
    ActionChunk { episode_id: obs.episode_id, step: obs.step, actions, ..ActionChunk::default() }
}
