//! Recordings: `cotbus run --record DIR` writes, for each episode, an MP4 whose frames are the
//! episode's steps and a Rerun recording with one entry per step on its timeline; both are read
//! back here with tools of their own (ffprobe, and Rerun's own decoder).

use cotbus_e2e::{cotbus, unique_id, Watchdog};
use std::collections::BTreeMap;
use std::path::Path;
use std::process::Command;
use std::time::Duration;

/// (frames, width, height) of a video, as ffprobe counts them by decoding.
fn probe(video: &Path) -> (u64, u64, u64) {
    let out = Command::new("ffprobe")
        .args(["-v", "error", "-count_frames", "-select_streams", "v:0"])
        .args(["-show_entries", "stream=nb_read_frames,width,height", "-of", "json"])
        .arg(video)
        .output()
        .expect("ffprobe runs (scripts/setup.sh installs ffmpeg)");
    assert!(out.status.success(), "ffprobe {}: {}", video.display(), String::from_utf8_lossy(&out.stderr));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let s = &v["streams"][0];
    let n = |f: &str| s[f].as_u64().or_else(|| s[f].as_str().and_then(|t| t.parse().ok())).unwrap();
    (n("nb_read_frames"), n("width"), n("height"))
}

/// Reads a recording back with Rerun's own decoder: per entity path (without the leading `/`),
/// the `step` times it has rows at, sorted.
fn steps_per_entity(path: &Path) -> BTreeMap<String, Vec<i64>> {
    let file = std::io::BufReader::new(
        std::fs::File::open(path).unwrap_or_else(|e| panic!("opening {}: {e}", path.display())),
    );
    let step = re_log_types::TimelineName::from("step");
    let messages = re_log_encoding::Decoder::<re_log_types::LogMsg>::decode_eager(file)
        .unwrap_or_else(|e| panic!("{} is not a Rerun recording: {e}", path.display()));
    let mut out: BTreeMap<String, Vec<i64>> = BTreeMap::new();
    for msg in messages {
        let msg = msg.unwrap_or_else(|e| panic!("decoding {}: {e}", path.display()));
        let re_log_types::LogMsg::ArrowMsg(_, arrow) = msg else { continue };
        let chunk =
            re_chunk::Chunk::from_arrow_msg(&arrow).unwrap_or_else(|e| panic!("a chunk of {}: {e}", path.display()));
        let Some(times) = chunk.timelines().get(&step) else { continue };
        let entity = chunk.entity_path().to_string().trim_start_matches('/').to_string();
        out.entry(entity).or_default().extend(times.times_raw().iter().copied());
    }
    for v in out.values_mut() {
        v.sort_unstable();
    }
    out
}

#[test]
fn a_recorded_run_leaves_a_video_and_a_timeline_of_every_step_of_each_episode() {
    let _w = Watchdog::arm("recording", Duration::from_secs(400));
    let dir = std::env::temp_dir().join(format!("cotbus-record-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let id = unique_id("record");
    let out = cotbus()
        .args(["run", "--id", id.as_str(), "--suite", "object", "--tasks", "0", "--seeds", "42", "--episodes", "2"])
        .args(["--actor", "skill", "--policy", "entity_swap", "--json", "--record"])
        .arg(&dir)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    cotbus_e2e::assert_clean(&id);
    let run: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let records = run["records"].as_array().unwrap();
    assert_eq!(records.len(), 2);
    let info: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("eval_info.json")).unwrap()).unwrap();
    assert_eq!(info["video_paths"].as_array().unwrap().len(), 2);
    for record in records {
        let steps = record["steps"].as_u64().unwrap();
        let rec = &record["recording"];
        assert_eq!(rec["missing_steps"], 0, "a recording lacks steps: {rec}");
        // One frame a step, the initial state included; two 256x256 cameras over the caption.
        let (frames, width, height) = probe(&dir.join(rec["video"].as_str().unwrap()));
        assert_eq!((frames, width, height), (steps + 1, 512, 304), "{rec}");
        let timeline = steps_per_entity(&dir.join(rec["rrd"].as_str().unwrap()));
        let every_step: Vec<i64> = (0..=steps as i64).collect();
        for entity in ["camera/agentview", "camera/wrist", "eef/path", "eef/gripper", "objects"] {
            assert_eq!(timeline.get(entity), Some(&every_step), "{entity} is not at every step");
        }
        // The CoT, the guard and the chunk once a chunk: every tenth step, from 0.
        let chunks = record["delivered"]["cot"]["chunks"].as_u64().unwrap() as usize;
        for entity in ["cot/raw", "cot/delivered", "action/chunk", "guard"] {
            let at = timeline.get(entity).unwrap_or_else(|| panic!("no {entity} in {timeline:?}"));
            assert_eq!(at.len(), chunks, "{entity}");
            assert!(at.iter().all(|s| s % 10 == 0), "{entity} at {at:?}");
        }
        assert!(timeline.keys().any(|k| k.starts_with("latency/")), "no latency in {:?}", timeline.keys());
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_campaign_records_only_the_cells_its_plan_names_and_the_report_lists_their_videos() {
    let _w = Watchdog::arm("recorded campaign", Duration::from_secs(400));
    let dir = std::env::temp_dir().join(format!("cotbus-record-plan-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let plan = dir.join("plan.toml");
    std::fs::write(
        &plan,
        "name = \"recorded\"\n[[run]]\nmodel = \"skill\"\nconditions = [\"clean\", \"entity_swap\"]\n\
         suites = [\"object\"]\ntasks = \"0-1\"\nseeds = [42]\nepisodes = 2\n\
         record = { conditions = [\"entity_swap\"], tasks = \"1\", episodes = 1 }\n",
    )
    .unwrap();
    let out = dir.join("run");
    let status = cotbus().args(["campaign", "--plan"]).arg(&plan).arg("--out").arg(&out).status().unwrap();
    assert!(status.success());
    let text = std::fs::read_to_string(out.join("episodes.jsonl")).unwrap();
    let records: Vec<serde_json::Value> = text.lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    assert_eq!(records.len(), 8);
    let recorded: Vec<&serde_json::Value> = records.iter().filter(|r| r.get("recording").is_some()).collect();
    assert_eq!(recorded.len(), 1, "recorded: {recorded:?}");
    let r = recorded[0];
    assert_eq!(
        (r["condition"].as_str(), r["task"].as_u64(), r["episode"].as_u64()),
        (Some("entity_swap"), Some(1), Some(0))
    );
    let video = out.join("recordings").join(r["recording"]["video"].as_str().unwrap());
    assert_eq!(probe(&video).0, r["steps"].as_u64().unwrap() + 1);
    // The report lists the video where LeRobot's eval_info does.
    assert!(cotbus().arg("report").arg(&out).status().unwrap().success());
    let info: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("eval_info.json")).unwrap()).unwrap();
    let listed = info["runs"]["skill/entity_swap"]["video_paths"].as_array().unwrap();
    assert_eq!(listed.len(), 1);
    assert!(out.join(listed[0].as_str().unwrap()).exists(), "{listed:?}");
    let _ = std::fs::remove_dir_all(&dir);
}
