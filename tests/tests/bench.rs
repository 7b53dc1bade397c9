//! `cotbus bench` is tested for correctness, not speed: every message arrives on every path,
//! once, in order and intact (or altered exactly where a corrupting policy sits), the figures and
//! logs are written, and nothing is left in shared memory.

use cotbus_e2e::Watchdog;
use std::process::{Command, Stdio};
use std::time::Duration;

#[test]
fn every_path_delivers_every_message_once_in_order_and_intact() {
    let _w = Watchdog::arm("bench", Duration::from_secs(240));
    let out = std::env::temp_dir().join(format!("cotbus-bench-test-{}", std::process::id()));
    let exe = cotbus_supervisor::constellation::bin_dir().unwrap().join("cotbus");
    let child = Command::new(exe)
        .args(["bench", "--payload-tokens", "16,1024", "--samples", "40", "--policy", "passthrough"])
        .args(["--policy", "random_tokens:fraction=0.5", "--policy", "entity_swap", "--wait", "event,spin", "--out"])
        .arg(&out)
        .arg("--json")
        .stdout(Stdio::piped())
        .spawn()
        .unwrap();
    let pid = child.id();
    let output = child.wait_with_output().unwrap();
    assert!(output.status.success(), "cotbus bench failed");
    let rows: Vec<serde_json::Value> =
        String::from_utf8(output.stdout).unwrap().lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    // 2 waits x 2 payloads x (direct, uds, tcp, uds-relay + intercepted and signed under each
    // of 3 policies); entity_swap changes message lengths, which must not be mistaken for losses.
    assert_eq!(rows.len(), 2 * 2 * 10, "{rows:#?}");
    assert!(rows.iter().any(|r| r["path"] == "uds-relay"), "no uds-relay rows");
    for r in &rows {
        let keys = ["path", "policy", "payload_tokens", "wait", "samples", "p50_ns", "p90_ns", "p99_ns", "p999_ns"];
        for k in keys.iter().chain(&["max_ns", "mean_ns"]) {
            assert!(r.get(*k).is_some(), "row lacks {k}: {r}");
        }
        let phases = if r["path"] == "intercepted" || r["path"] == "signed" { 1 } else { 3 };
        assert_eq!(r["sent"], 40 * phases, "{r}");
        assert_eq!(r["delivered"], r["sent"], "lost messages: {r}");
        assert_eq!(r["lost"], 0, "{r}");
        assert_eq!(r["reordered"], 0, "{r}");
        let corrupting = r["policy"] != "passthrough" && r["policy"] != "none";
        if corrupting {
            assert!(r["altered"].as_u64().unwrap() > 30, "the policy left payloads whole: {r}");
        } else {
            assert_eq!(r["altered"], 0, "payload damaged in transit: {r}");
        }
        let p = |k: &str| r[k].as_u64().unwrap();
        assert!(p("p50_ns") > 0 && p("p50_ns") <= p("p99_ns") && p("p99_ns") <= p("max_ns"), "{r}");
    }
    for f in [
        "summary.json",
        "latency_vs_payload.svg",
        "latency_vs_payload.png",
        "cdf_1024.svg",
        "hdr/event_intercepted_passthrough_1024.hlog",
    ] {
        assert!(out.join(f).exists(), "{f} not written");
    }
    // What a relay adds is given for the iceoryx2 relay and, beside it, for the socket relay.
    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("summary.json")).unwrap()).unwrap();
    let added = summary["added"].as_array().unwrap();
    assert_eq!(added.len(), 2 * 2 * 3);
    assert!(added.iter().all(|a| a["uds_relay_added_p50_ns"].is_i64() && a["uds_relay_added_p99_ns"].is_i64()));
    // Each relay's CPU time per message it forwarded: a forward is never free.
    for a in added {
        for k in ["relay_cpu_ns_per_message", "uds_relay_cpu_ns_per_message"] {
            assert!(a[k].as_u64().is_some_and(|ns| ns > 0), "{k}: {a}");
        }
    }
    // The hop's work alone, beside the paths: a copy of each payload size is timed.
    let work = summary["work"].as_array().unwrap();
    assert_eq!(work.iter().map(|w| w["payload_tokens"].as_u64().unwrap()).collect::<Vec<_>>(), [16, 1024]);
    for w in work {
        for k in ["copy_p50_ns", "copy_p99_ns", "sign_p50_ns", "verify_p50_ns"] {
            assert!(w[k].is_u64(), "{k}: {w}");
        }
    }
    let sockets: Vec<String> = std::fs::read_dir(std::env::temp_dir())
        .unwrap()
        .filter_map(|e| e.ok().map(|e| e.file_name().to_string_lossy().into_owned()))
        .filter(|n| n.starts_with(&format!("cotbus-bench-b{pid}-")))
        .collect();
    assert!(sockets.is_empty(), "bench left sockets behind: {sockets:?}");
    let leftovers: Vec<String> = std::fs::read_dir("/dev/shm")
        .unwrap()
        .filter_map(|e| e.ok().map(|e| e.file_name().to_string_lossy().into_owned()))
        .filter(|n| n.starts_with(&format!("iox2_cb_b{pid}-")))
        .collect();
    assert!(leftovers.is_empty(), "bench left shared memory behind: {leftovers:?}");
    std::fs::remove_dir_all(&out).unwrap();
}
