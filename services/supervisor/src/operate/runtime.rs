//! Where a constellation keeps its files: a private per-user runtime directory.
//!
//! The root is `$XDG_RUNTIME_DIR/cotbus` where the user has a private one, else
//! `/tmp/cotbus-<uid>`.
//! Every directory on the way is created 0700 and checked on every start: a directory of this
//! user, not a symlink, with no access for group or others; anything else is refused by name.
//! Under the root, `state/<id>/` holds a constellation's state and desired policies and
//! `logs/<id>/` its services' logs. Files are created without following symlinks (`O_NOFOLLOW`),
//! so a planted link cannot redirect a write.

use std::fs::{DirBuilder, File, OpenOptions};
use std::io::Write;
use std::os::unix::fs::{DirBuilderExt, MetadataExt, OpenOptionsExt, PermissionsExt};
use std::path::{Path, PathBuf};

/// Errors of the runtime directory, each naming the path.
#[derive(Debug, thiserror::Error)]
pub enum RuntimeError {
    #[error("refusing {}: {why}", path.display())]
    NotPrivate { path: PathBuf, why: String },
    #[error("{}: {source}", path.display())]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> RuntimeError + '_ {
    move |source| RuntimeError::Io { path: path.to_path_buf(), source }
}

/// The runtime root (not created; see [`private_dir`]): under `$XDG_RUNTIME_DIR` when it names
/// a private directory of this user, else `/tmp/cotbus-<uid>` (a login without a runtime
/// directory, or with one that is missing or shared, still gets a private folder).
pub fn root() -> PathBuf {
    match std::env::var_os("XDG_RUNTIME_DIR").filter(|d| !d.is_empty()).map(PathBuf::from) {
        Some(dir) if check_private(&dir).is_ok() => dir.join("cotbus"),
        _ => PathBuf::from(format!("/tmp/cotbus-{}", nix::unistd::geteuid())),
    }
}

/// Creates `path` (0700) if it is missing, or checks that the one found is this user's private
/// directory. A directory this call created is private by construction; checking only one found
/// keeps the window in which a sweep can remove a fresh, empty level ([`folder_in`]) to one call.
pub fn private_dir(path: &Path) -> Result<(), RuntimeError> {
    match DirBuilder::new().mode(0o700).create(path) {
        Ok(()) => Ok(()),
        Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => check_private(path),
        Err(e) => Err(io(path)(e)),
    }
}

/// Checks that `path` is a directory of this user, not a symlink, closed to group and others.
pub fn check_private(path: &Path) -> Result<(), RuntimeError> {
    let meta = std::fs::symlink_metadata(path).map_err(io(path))?;
    let refuse = |why: String| Err(RuntimeError::NotPrivate { path: path.to_path_buf(), why });
    if meta.file_type().is_symlink() {
        return refuse("it is a symlink".into());
    }
    if !meta.is_dir() {
        return refuse("it is not a directory".into());
    }
    let uid = nix::unistd::geteuid().as_raw();
    if meta.uid() != uid {
        return refuse(format!("it is owned by uid {}, not {uid}", meta.uid()));
    }
    let mode = meta.permissions().mode() & 0o777;
    if mode & 0o077 != 0 {
        return refuse(format!("its mode is {mode:o}; it must be 700"));
    }
    Ok(())
}

/// The private folder `root/<kind>/<id>`, created and checked on the way.
///
/// Another constellation stopping at the same moment may remove `root` or `root/<kind>` while
/// they are still empty ([`remove_empty_folders`]), between our creating a level and the next:
/// a level that vanished under us is created again, for up to [`FOLDER_RETRY_FOR`]. Once
/// `<id>` exists its parents are not empty and no sweep can remove them.
fn folder(kind: &str, id: &str) -> Result<PathBuf, RuntimeError> {
    folder_in(&root(), kind, id)
}

/// How long a start goes on re-creating levels removed under it. A stop removes an empty level
/// once, so one retry is the usual case; the bound is in time rather than in attempts because
/// on a loaded machine a sweeping thread can win many attempts in a row within a millisecond.
const FOLDER_RETRY_FOR: std::time::Duration = std::time::Duration::from_secs(5);

fn folder_in(root: &Path, kind: &str, id: &str) -> Result<PathBuf, RuntimeError> {
    let kind_dir = root.join(kind);
    let dir = kind_dir.join(id);
    let deadline = std::time::Instant::now() + FOLDER_RETRY_FOR;
    loop {
        let made = [root, &kind_dir, &dir].into_iter().try_for_each(private_dir);
        match made {
            Err(RuntimeError::Io { source, .. })
                if source.kind() == std::io::ErrorKind::NotFound && std::time::Instant::now() < deadline => {}
            other => return other.map(|()| dir),
        }
    }
}

/// The state folder of constellation `id` (created, checked).
pub fn state_dir(id: &str) -> Result<PathBuf, RuntimeError> {
    folder("state", id)
}

/// Where the state folder of `id` is, without creating anything (for readers).
pub fn state_path(id: &str) -> PathBuf {
    root().join("state").join(id)
}

/// The state folders present (one per constellation with state), for `down --stale`.
pub fn state_ids() -> Vec<String> {
    let dir = root().join("state");
    if check_private(&dir).is_err() {
        return Vec::new();
    }
    let Ok(entries) = std::fs::read_dir(&dir) else { return Vec::new() };
    entries.flatten().map(|e| e.file_name().to_string_lossy().into_owned()).collect()
}

/// The log folder of constellation `id`: `base/<id>` when the config names a base, else the
/// runtime root's `logs/<id>` (created, checked).
pub fn log_dir(id: &str, base: Option<&Path>) -> Result<PathBuf, RuntimeError> {
    match base {
        None => folder("logs", id),
        Some(base) => {
            std::fs::create_dir_all(base).map_err(io(base))?;
            let dir = base.join(id);
            private_dir(&dir)?;
            Ok(dir)
        }
    }
}

/// Opens `path` for appending, created 0600 if missing; a symlink there is refused.
pub fn open_append(path: &Path) -> Result<File, RuntimeError> {
    OpenOptions::new()
        .create(true)
        .append(true)
        .mode(0o600)
        .custom_flags(libc::O_NOFOLLOW | libc::O_CLOEXEC)
        .open(path)
        .map_err(|e| match e.raw_os_error() {
            Some(libc::ELOOP) => RuntimeError::NotPrivate { path: path.to_path_buf(), why: "it is a symlink".into() },
            _ => io(path)(e),
        })
}

/// Writes `bytes` to `dir/name` atomically: a fresh temporary file (never an existing one, never
/// through a link), then a rename over the name (which replaces a planted link, not its target).
pub fn write_atomically(dir: &Path, name: &str, bytes: &[u8]) -> Result<(), RuntimeError> {
    let tmp = dir.join(format!(".{name}.{}.tmp", std::process::id()));
    let _ = std::fs::remove_file(&tmp);
    let mut file = OpenOptions::new()
        .write(true)
        .create_new(true)
        .mode(0o600)
        .custom_flags(libc::O_NOFOLLOW | libc::O_CLOEXEC)
        .open(&tmp)
        .map_err(io(&tmp))?;
    file.write_all(bytes).map_err(io(&tmp))?;
    let target = dir.join(name);
    std::fs::rename(&tmp, &target).map_err(io(&target))
}

/// Removes the state and log folders' parents when they are empty (after the last constellation).
pub fn remove_empty_folders() {
    let root = root();
    for kind in ["state", "logs"] {
        let _ = std::fs::remove_dir(root.join(kind));
    }
    let _ = std::fs::remove_dir(&root);
}

/// What identifies a running process beyond its pid (which the kernel reuses): its start time
/// (clock ticks since boot, `/proc/<pid>/stat` field 22) and its executable.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct ProcessIdentity {
    pub pid: u32,
    pub start_ticks: u64,
    pub exe: PathBuf,
}

impl ProcessIdentity {
    /// The identity of the running process `pid`, if it runs and can be read.
    pub fn of(pid: u32) -> Option<Self> {
        let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
        // The command name (field 2) is in parentheses and may hold spaces: count after it.
        let after = &stat[stat.rfind(')')? + 1..];
        let start_ticks = after.split_whitespace().nth(19)?.parse().ok()?;
        let exe = std::fs::read_link(format!("/proc/{pid}/exe")).ok()?;
        let exe = PathBuf::from(exe.to_string_lossy().trim_end_matches(" (deleted)"));
        Some(Self { pid, start_ticks, exe })
    }

    /// Whether the process recorded as `self` is the one running under its pid now.
    pub fn is_running(&self) -> bool {
        Self::of(self.pid).is_some_and(|now| now == *self)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn scratch(tag: &str) -> PathBuf {
        let dir = std::env::temp_dir().join(format!("cotbus-runtime-{tag}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        dir
    }

    #[test]
    fn a_folder_is_made_while_another_constellation_sweeps_the_empty_parents() {
        let root = scratch("sweep");
        let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
        let sweeper = {
            let (root, stop) = (root.clone(), stop.clone());
            std::thread::spawn(move || {
                while !stop.load(std::sync::atomic::Ordering::Relaxed) {
                    let _ = std::fs::remove_dir(root.join("logs"));
                    let _ = std::fs::remove_dir(&root);
                }
            })
        };
        for n in 0..300 {
            let dir = folder_in(&root, "logs", &format!("c{n}")).unwrap();
            assert!(dir.is_dir());
            std::fs::remove_dir(&dir).unwrap();
        }
        stop.store(true, std::sync::atomic::Ordering::Relaxed);
        sweeper.join().unwrap();
        let _ = std::fs::remove_dir_all(&root);
    }

    #[test]
    fn a_shared_or_linked_directory_is_refused_by_name() {
        let dir = scratch("modes");
        private_dir(&dir).unwrap();
        std::fs::set_permissions(&dir, std::fs::Permissions::from_mode(0o755)).unwrap();
        let e = private_dir(&dir).unwrap_err().to_string();
        assert!(e.contains("mode is 755") && e.contains(&dir.display().to_string()), "{e}");
        std::fs::set_permissions(&dir, std::fs::Permissions::from_mode(0o700)).unwrap();
        let link = scratch("link");
        std::os::unix::fs::symlink(&dir, &link).unwrap();
        assert!(private_dir(&link).unwrap_err().to_string().contains("is a symlink"));
        std::fs::remove_file(&link).unwrap();
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn files_are_never_written_through_a_planted_link() {
        let dir = scratch("files");
        private_dir(&dir).unwrap();
        let victim = dir.join("victim.txt");
        std::fs::write(&victim, b"untouched").unwrap();
        let log = dir.join("service.log");
        std::os::unix::fs::symlink(&victim, &log).unwrap();
        let e = open_append(&log).unwrap_err().to_string();
        assert!(e.contains("is a symlink") && e.contains("service.log"), "{e}");
        // A planted link at the state file's name is replaced, its target left alone.
        let state = dir.join("state.json");
        std::os::unix::fs::symlink(&victim, &state).unwrap();
        write_atomically(&dir, "state.json", b"{}").unwrap();
        assert_eq!(std::fs::read(&victim).unwrap(), b"untouched");
        assert!(!std::fs::symlink_metadata(&state).unwrap().file_type().is_symlink());
        assert_eq!(std::fs::metadata(&state).unwrap().permissions().mode() & 0o777, 0o600);
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn a_process_is_known_by_its_start_time_and_executable() {
        let me = ProcessIdentity::of(std::process::id()).unwrap();
        assert!(me.is_running());
        assert!(!ProcessIdentity { start_ticks: me.start_ticks + 1, ..me.clone() }.is_running());
        assert!(!ProcessIdentity { exe: "/bin/true".into(), ..me }.is_running());
    }
}
