//! The runtime directory is a boundary: a symlink planted at a log's name, a state file planted
//! for a constellation, and a reserved id are each refused with a clear error, and nothing
//! outside the constellation's own files is touched.

use cotbus_e2e::{assert_clean, cotbus, running, unique_id, Watchdog};
use cotbus_supervisor::runtime;
use std::process::{Command, Output, Stdio};
use std::time::Duration;

fn stderr_of(out: &Output) -> String {
    String::from_utf8_lossy(&out.stderr).into_owned()
}

#[test]
fn a_symlink_planted_at_a_log_is_refused_and_its_target_untouched() {
    let _w = Watchdog::arm("planted log link", Duration::from_secs(60));
    let id = unique_id("loglink");
    // Where `cotbus up` will put this constellation's logs (the suite may point them elsewhere).
    let base = std::env::var_os("COTBUS_LOG_DIR").filter(|d| !d.is_empty()).map(std::path::PathBuf::from);
    let logs = runtime::log_dir(id.as_str(), base.as_deref()).unwrap();
    let victim = std::env::temp_dir().join(format!("cotbus-victim-{}", std::process::id()));
    std::fs::write(&victim, b"not a log").unwrap();
    std::os::unix::fs::symlink(&victim, logs.join("simulator.log")).unwrap();
    let out = cotbus().args(["up", "--id", id.as_str()]).stdout(Stdio::null()).output().unwrap();
    let stderr = stderr_of(&out);
    assert_eq!(out.status.code(), Some(1), "{stderr}");
    assert!(stderr.contains("simulator.log") && stderr.contains("is a symlink"), "{stderr}");
    assert_eq!(std::fs::read(&victim).unwrap(), b"not a log", "the link's target was written");
    assert!(!runtime::state_path(id.as_str()).exists(), "the refused start left its state");
    assert_clean(&id);
    std::fs::remove_dir_all(&logs).unwrap();
    std::fs::remove_file(&victim).unwrap();
}

#[test]
fn down_never_signals_a_process_a_planted_state_file_names() {
    let _w = Watchdog::arm("planted state", Duration::from_secs(60));
    let id = unique_id("planted");
    let mut bystander = Command::new("sleep").arg("30").spawn().unwrap();
    let pid = bystander.id();
    // Once with a bare pid, once with the bystander's true start time and executable.
    let identity = runtime::ProcessIdentity::of(pid).unwrap();
    for supervisor in [serde_json::Value::Null, serde_json::to_value(&identity).unwrap()] {
        let dir = runtime::state_dir(id.as_str()).unwrap();
        let state = serde_json::json!({
            "id": id.as_str(), "supervisor_pid": pid, "actor": "skill", "reasoner": "oracle",
            "topology": "intercepted", "supervisor": supervisor, "ready": true,
            "services": [{"name": "cotbus-simulator", "pid": pid, "started_unix": 0, "restarts": 0,
                          "log": "/dev/null", "identity": supervisor}],
        });
        runtime::write_atomically(&dir, "state.json", state.to_string().as_bytes()).unwrap();
        let out = cotbus().args(["down", "--id", id.as_str()]).output().unwrap();
        let stderr = stderr_of(&out);
        assert!(!stderr.contains("panicked"), "{stderr}");
        std::thread::sleep(Duration::from_millis(100));
        assert!(running(pid), "down signalled the bystander (state {state}): {stderr}");
        if supervisor.is_null() {
            assert!(out.status.success(), "{stderr}");
            assert!(!dir.exists(), "the stale state was not removed");
        } else {
            assert_eq!(out.status.code(), Some(1), "{stderr}");
            assert!(stderr.contains("not a `cotbus` process"), "{stderr}");
            std::fs::remove_dir_all(&dir).unwrap();
        }
    }
    let _ = bystander.kill();
    let _ = bystander.wait();
    runtime::remove_empty_folders();
    assert_clean(&id);
}

#[test]
fn reserved_and_malformed_ids_are_refused_by_name() {
    for (id, expected) in [("logs", "is reserved"), ("state", "is reserved"), ("../x", "invalid constellation id")] {
        let out = cotbus().args(["up", "--id", id]).stdout(Stdio::null()).output().unwrap();
        let stderr = stderr_of(&out);
        assert_eq!(out.status.code(), Some(1), "{stderr}");
        assert!(stderr.contains(expected) && stderr.contains(id), "{id}: {stderr}");
    }
}
