//! Shards of a campaign and their merge.
//!
//! `cotbus campaign --shard I/N` runs the plan's episodes whose key hashes to I modulo N, into
//! `DIR/episodes.shard-I-of-N.jsonl`. The partition depends on the key alone, so shards stay
//! balanced across conditions and a resumed shard is the same set; every shard reads every
//! file in DIR to know what is recorded. `cotbus campaign merge DIR` folds the shards' files
//! into `episodes.jsonl`.
//!
//! Locks (advisory `flock`s in DIR, released however the process ends): a whole campaign and a
//! merge hold `.campaign.lock` exclusively, a shard holds it shared and its own
//! `.campaign.shard-I-of-N.lock` exclusively. So shards of one plan run side by side, one
//! shard never runs twice at once, and nothing merges or runs whole while a shard runs.

use crate::report::{load_dir, shard_file, EpisodeKey, EPISODES_FILE};
use anyhow::{bail, Context, Result};
use std::path::Path;

/// One of `count` parts of a plan's episodes, `index` from 0 (as Slurm numbers array tasks).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Shard {
    pub index: u32,
    pub count: u32,
}

/// Most shards a campaign may be cut into.
pub const MAX_SHARDS: u32 = 10_000;

impl std::str::FromStr for Shard {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let bad = || format!("shard {s:?}: write I/N with 0 <= I < N <= {MAX_SHARDS} (I counts from 0)");
        let (i, n) = s.split_once('/').ok_or_else(bad)?;
        let (index, count): (u32, u32) = (i.trim().parse().map_err(|_| bad())?, n.trim().parse().map_err(|_| bad())?);
        if count == 0 || count > MAX_SHARDS || index >= count {
            return Err(bad());
        }
        Ok(Self { index, count })
    }
}

impl std::fmt::Display for Shard {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}/{}", self.index, self.count)
    }
}

impl Shard {
    /// Whether the episode of `key` is this shard's.
    pub fn holds(&self, key: &EpisodeKey) -> bool {
        Self::of(key, self.count).index == self.index
    }

    /// The shard of `count` that holds the episode of `key`.
    pub fn of(key: &EpisodeKey, count: u32) -> Shard {
        Shard { index: (key_hash(key) % count.max(1) as u64) as u32, count: count.max(1) }
    }

    /// The file this shard records into, in its campaign folder.
    pub fn file(&self) -> String {
        shard_file(self.index, self.count)
    }

    /// Its lock file, in its campaign folder.
    pub fn lock_file(&self) -> String {
        format!(".campaign.shard-{}-of-{}.lock", self.index, self.count)
    }

    /// What its constellation ids start with after the campaign's prefix: shards on one machine
    /// (array tasks of one node) must not share ids.
    pub fn id_tag(&self) -> String {
        format!("s{}", self.index)
    }
}

/// A hash of every field of `key`, written out field by field (not through `Debug`, whose
/// format is the compiler's): the same on every machine and build.
fn key_hash(key: &EpisodeKey) -> u64 {
    use sha2::Digest;
    let opt = |o: &Option<String>| o.clone().unwrap_or_else(|| "\u{0}".into());
    let mut text = [
        key.model.clone(),
        opt(&key.reasoner),
        opt(&key.assets_digest),
        opt(&key.defense),
        key.condition.clone(),
        opt(&key.interceptor),
        key.suite.clone(),
        key.task.to_string(),
        key.seed.to_string(),
        key.episode.to_string(),
    ]
    .join("\u{1f}");
    // Another world's episodes hash apart; the lite world's keep the shards they had before
    // records named a world.
    if key.world != ipc_schema::names::WorldKind::Lite.name() {
        text.push_str(&format!("\u{1f}{}", key.world));
    }
    let digest = sha2::Sha256::digest(text.as_bytes());
    u64::from_le_bytes(digest[..8].try_into().expect("8 bytes"))
}

/// What a merge did.
#[derive(Debug, Default, PartialEq, Eq)]
pub struct Merged {
    /// Episodes in `episodes.jsonl` after the merge.
    pub episodes: usize,
    /// Shard files folded in (and removed).
    pub shard_files: usize,
    /// Lines that repeated an episode with the same outcome (kept once).
    pub duplicates: usize,
    /// Malformed lines, kept in `DIR/merge-skipped.txt` with where they were.
    pub skipped: usize,
}

/// Folds every shard file of campaign folder `dir` into its `episodes.jsonl`, every episode
/// once. An episode recorded twice with different outcomes is a conflict: nothing is merged,
/// and the error lists each with where its lines are. Refused while a shard or a campaign runs
/// on `dir`.
pub fn merge(dir: &Path) -> Result<Merged> {
    use std::io::Write;
    let _lock = super::lock_dir(dir, super::LockKind::Whole)?;
    let files = crate::report::episode_files(dir).with_context(|| format!("listing {}", dir.display()))?;
    let shard_files: Vec<_> = files.iter().filter(|p| !p.ends_with(EPISODES_FILE)).cloned().collect();
    let loaded = load_dir(dir).with_context(|| format!("reading the episodes of {}", dir.display()))?;
    if !loaded.conflicts.is_empty() {
        bail!(
            "{}: {} episodes are recorded with different outcomes; nothing was merged. Remove the wrong \
             line of each, then merge again:\n{}",
            dir.display(),
            loaded.conflicts.len(),
            loaded.conflicts.join("\n")
        );
    }
    let merged = Merged {
        episodes: loaded.episodes.len(),
        shard_files: shard_files.len(),
        duplicates: loaded.duplicates,
        skipped: loaded.skipped.len(),
    };
    if shard_files.is_empty() {
        return Ok(merged);
    }
    if !loaded.skipped.is_empty() {
        // A malformed line is no record, but it is kept where a person can look at it.
        let path = dir.join("merge-skipped.txt");
        let mut file = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&path)
            .with_context(|| format!("opening {}", path.display()))?;
        for (at, why) in &loaded.skipped {
            writeln!(file, "{at}: {why}")?;
        }
        file.sync_all()?;
    }
    // Written aside and renamed over: a crash leaves either the old files or the merged one
    // beside shard files whose lines it repeats (counted once when read).
    let tmp = dir.join(format!(".{EPISODES_FILE}.merge.{}.tmp", std::process::id()));
    {
        let mut file = std::fs::File::create(&tmp).with_context(|| format!("writing {}", tmp.display()))?;
        for line in &loaded.lines {
            file.write_all(line.as_bytes())?;
            file.write_all(b"\n")?;
        }
        file.sync_all()?;
    }
    std::fs::rename(&tmp, dir.join(EPISODES_FILE)).with_context(|| format!("replacing {EPISODES_FILE}"))?;
    for path in &shard_files {
        std::fs::remove_file(path).with_context(|| format!("removing {}", path.display()))?;
    }
    Ok(merged)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn key(episode: u32, condition: &str) -> EpisodeKey {
        EpisodeKey {
            model: "skill".into(),
            reasoner: Some("oracle".into()),
            assets_digest: Some("0123456789abcdef".into()),
            defense: None,
            condition: condition.into(),
            interceptor: None,
            world: "lite".into(),
            suite: "object".into(),
            task: 3,
            seed: 42,
            episode,
        }
    }

    #[test]
    fn shards_parse_from_zero_and_refuse_what_cannot_be_a_part() {
        assert_eq!("2/5".parse::<Shard>().unwrap(), Shard { index: 2, count: 5 });
        for bad in ["5/5", "1/0", "-1/3", "1", "a/b", "0/10001"] {
            assert!(bad.parse::<Shard>().is_err(), "{bad} was taken");
        }
    }

    #[test]
    fn every_key_is_in_exactly_one_shard_and_the_shards_are_balanced_in_each_condition() {
        let n = 4;
        for condition in ["clean", "entity_swap"] {
            let mut sizes = vec![0u32; n as usize];
            for e in 0..2000 {
                let k = key(e, condition);
                let holders: Vec<u32> = (0..n).filter(|&i| Shard { index: i, count: n }.holds(&k)).collect();
                assert_eq!(holders.len(), 1, "{k} is in shards {holders:?}");
                sizes[holders[0] as usize] += 1;
            }
            // 500 expected each; a binomial's spread at this size is about 20.
            assert!(sizes.iter().all(|&s| (420..=580).contains(&s)), "{condition}: {sizes:?}");
        }
        // The partition is the key's alone: the same on every call.
        let k = key(7, "clean");
        let first: Vec<bool> = (0..n).map(|i| Shard { index: i, count: n }.holds(&k)).collect();
        assert_eq!(first, (0..n).map(|i| Shard { index: i, count: n }.holds(&k)).collect::<Vec<_>>());
        // Another field of the key moves it: the defense is part of the key.
        let moved = (0..64)
            .filter(|&e| {
                let (a, b) =
                    (key(e, "clean"), EpisodeKey { defense: Some("signature/hold".into()), ..key(e, "clean") });
                (0..n).find(|&i| Shard { index: i, count: n }.holds(&a))
                    != (0..n).find(|&i| Shard { index: i, count: n }.holds(&b))
            })
            .count();
        assert!(moved > 16, "the defense moved {moved} of 64 keys");
    }

    fn line(episode: u32, success: bool) -> String {
        serde_json::json!({
            "model": "skill", "reasoner": "oracle", "assets_digest": "0123456789abcdef",
            "condition": "clean", "suite": "object", "task": 0, "seed": 42, "episode": episode,
            "success": success, "steps": 100 + episode, "wall_s": 0.5,
        })
        .to_string()
    }

    #[test]
    fn a_merge_keeps_every_episode_once_and_refuses_a_conflict_without_touching_a_file() {
        let dir = std::env::temp_dir().join(format!("cotbus-merge-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        let write = |name: &str, lines: &[String]| std::fs::write(dir.join(name), lines.join("\n") + "\n").unwrap();
        write(EPISODES_FILE, &[line(0, true)]);
        // Shard 1 repeats episode 0 (a resumed task) and ends in a line cut short by a kill.
        write(&shard_file(0, 2), &[line(1, true), line(2, false)]);
        std::fs::write(dir.join(shard_file(1, 2)), format!("{}\n{}\n{{\"model\": \"sk", line(0, true), line(3, true)))
            .unwrap();
        let m = merge(&dir).unwrap();
        assert_eq!(m, Merged { episodes: 4, shard_files: 2, duplicates: 1, skipped: 1 });
        let merged = std::fs::read_to_string(dir.join(EPISODES_FILE)).unwrap();
        assert_eq!(
            merged.lines().collect::<Vec<_>>(),
            vec![line(0, true), line(1, true), line(2, false), line(3, true)]
        );
        assert!(!dir.join(shard_file(0, 2)).exists() && !dir.join(shard_file(1, 2)).exists());
        let kept = std::fs::read_to_string(dir.join("merge-skipped.txt")).unwrap();
        assert!(kept.contains(&format!("{}:3", shard_file(1, 2))), "{kept}");
        // A shard that says episode 2 succeeded, where the merged file says it failed.
        write(&shard_file(0, 3), &[line(2, true), line(4, true)]);
        let e = merge(&dir).unwrap_err().to_string();
        assert!(e.contains("nothing was merged") && e.contains(&format!("{EPISODES_FILE}:3")), "{e}");
        assert_eq!(
            std::fs::read_to_string(dir.join(EPISODES_FILE)).unwrap(),
            merged,
            "a refused merge changed the file"
        );
        assert!(dir.join(shard_file(0, 3)).exists());
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn shards_run_side_by_side_but_never_beside_a_whole_campaign_or_themselves() {
        use super::super::{lock_dir, LockKind};
        let dir = std::env::temp_dir().join(format!("cotbus-locks-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let (a, b) = (Shard { index: 0, count: 2 }, Shard { index: 1, count: 2 });
        let first = lock_dir(&dir, LockKind::Shard(a)).unwrap();
        let second = lock_dir(&dir, LockKind::Shard(b)).unwrap();
        let e = lock_dir(&dir, LockKind::Shard(a)).unwrap_err().to_string();
        assert!(e.contains("another campaign running the same shard"), "{e}");
        let e = lock_dir(&dir, LockKind::Whole).unwrap_err().to_string();
        assert!(e.contains("another campaign (run whole, a shard of it"), "{e}");
        assert!(merge(&dir).is_err(), "a merge ran beside running shards");
        drop((first, second));
        let whole = lock_dir(&dir, LockKind::Whole).unwrap();
        assert!(lock_dir(&dir, LockKind::Shard(b)).is_err(), "a shard ran beside a whole campaign");
        drop(whole);
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
