//! Run directories that never lose a user's files.
//!
//! A run writes only through its [`RunDir`], which keeps two files of its own in the
//! directory:
//!
//! - `.icemelt-files`, the run's file list: one line per directory it created, per temporary
//!   file it was about to create, and per version of each file it wrote (length and SHA-256),
//!   appended *before* the write it describes, so a kill at any point leaves a list that
//!   still proves every file on disk;
//! - `.icemelt-lock`, held with an advisory lock (`flock`) for as long as the run lives and
//!   holding its process id. The kernel drops the lock when the process ends in any way, so
//!   a lock file left by a killed run is stale and taken over; a live one makes a second run
//!   into the same directory fail with exit 2, naming the first run's pid.
//!
//! Reusing a directory ([`RunDir::claim`]) first proves every entry in it: a file whose
//! length and SHA-256 equal a version the list recorded, a temporary or a directory the list
//! recorded, or a nested run directory (a `compare` side) proved the same way by its own list.
//! Anything else (a file the user added or edited, a symlink, a directory of their own)
//! refuses the run with exit 2 and the names of the unknown entries; nothing is deleted then.
//! Otherwise exactly the proved files are deleted, then the recorded directories that are
//! left empty (never a recursive delete). Every overwrite during a run is proved the same way
//! first.

use std::collections::{BTreeMap, BTreeSet};
use std::fs::File;
use std::io::{BufRead, BufReader, Read, Write};
use std::path::{Component, Path, PathBuf};
use std::sync::{Arc, Mutex};

use sha2::{Digest, Sha256};

use crate::error::Error;

/// Name of the file list inside a run directory.
pub const FILE_LIST: &str = ".icemelt-files";
/// Name of the lock file inside a run directory.
pub const LOCK: &str = ".icemelt-lock";
const HEADER: &str = "icemelt-files 1";

/// SHA-256 of bytes, as lowercase hex.
pub fn sha256_bytes(bytes: &[u8]) -> String {
    hex(&Sha256::digest(bytes))
}

fn hex(d: &[u8]) -> String {
    d.iter().map(|b| format!("{b:02x}")).collect()
}

fn sha256_file(path: &Path) -> std::io::Result<(u64, String)> {
    let mut f = File::open(path)?;
    let mut h = Sha256::new();
    let mut buf = vec![0u8; 1 << 16];
    let mut len = 0u64;
    loop {
        let n = f.read(&mut buf)?;
        if n == 0 {
            break;
        }
        len += n as u64;
        h.update(&buf[..n]);
    }
    Ok((len, hex(&h.finalize())))
}

/// What an earlier run's file list recorded.
#[derive(Default, Debug)]
struct Recorded {
    /// Every version written of each file: (length, SHA-256).
    files: BTreeMap<String, BTreeSet<(u64, String)>>,
    temps: BTreeSet<String>,
    dirs: BTreeSet<String>,
    runs: BTreeSet<String>,
}

impl Recorded {
    fn read(list: &Path) -> std::io::Result<Recorded> {
        let mut r = Recorded::default();
        let f = BufReader::new(File::open(list)?);
        let mut lines = f.lines();
        match lines.next() {
            Some(Ok(h)) if h == HEADER => {}
            _ => return Ok(r),
        }
        for line in lines {
            // A line cut short by a kill does not parse (or names a file that then fails its
            // proof): either way it proves nothing.
            let Ok(line) = line else { break };
            let mut parts = line.splitn(2, ' ');
            let (Some(kind), Some(rest)) = (parts.next(), parts.next()) else {
                continue;
            };
            match kind {
                "F" => {
                    let mut p = rest.splitn(3, ' ');
                    if let (Some(len), Some(sha), Some(rel)) = (p.next(), p.next(), p.next()) {
                        if let (Ok(len), 64) = (len.parse::<u64>(), sha.len()) {
                            r.files
                                .entry(rel.to_string())
                                .or_default()
                                .insert((len, sha.to_string()));
                        }
                    }
                }
                "T" => {
                    r.temps.insert(rest.to_string());
                }
                "D" => {
                    r.dirs.insert(rest.to_string());
                }
                "R" => {
                    r.runs.insert(rest.to_string());
                }
                _ => {}
            }
        }
        Ok(r)
    }

    fn proves(&self, rel: &str, path: &Path) -> std::io::Result<bool> {
        match self.files.get(rel) {
            Some(versions) => {
                let len = std::fs::symlink_metadata(path)?.len();
                if !versions.iter().any(|(l, _)| *l == len) {
                    return Ok(false);
                }
                let got = sha256_file(path)?;
                Ok(versions.contains(&got))
            }
            None => Ok(false),
        }
    }
}

/// The outcome of proving a directory: what would be deleted, and what cannot be.
#[derive(Default, Debug)]
struct Proof {
    files: Vec<PathBuf>,
    dirs: Vec<PathBuf>,
    unknown: Vec<String>,
    live: Vec<String>,
}

fn rel_string(rel: &Path) -> String {
    rel.components()
        .map(|c| c.as_os_str().to_string_lossy().into_owned())
        .collect::<Vec<_>>()
        .join("/")
}

/// Proves every entry of run directory `root` (shown as `shown` in messages) against its own
/// file list; nested run directories recursively.
fn prove(root: &Path, shown: &str, proof: &mut Proof) -> std::io::Result<()> {
    let list = root.join(FILE_LIST);
    if !list.is_file() {
        proof.unknown.push(format!("{shown}(no {FILE_LIST})"));
        return Ok(());
    }
    let rec = Recorded::read(&list)?;
    if lock_is_held(root) {
        proof.live.push(shown.trim_end_matches('/').to_string());
    }
    walk(root, root, shown, &rec, proof)?;
    Ok(())
}

fn walk(
    root: &Path,
    dir: &Path,
    shown: &str,
    rec: &Recorded,
    proof: &mut Proof,
) -> std::io::Result<()> {
    let mut entries: Vec<_> = std::fs::read_dir(dir)?.collect::<Result<_, _>>()?;
    entries.sort_by_key(|e| e.file_name());
    for e in entries {
        let path = e.path();
        let rel = rel_string(path.strip_prefix(root).expect("inside root"));
        let meta = std::fs::symlink_metadata(&path)?;
        if dir == root && (rel == FILE_LIST || rel == LOCK) {
            continue;
        }
        if meta.is_dir() {
            if rec.runs.contains(&rel) {
                let before = proof.unknown.len();
                prove(&path, &format!("{shown}{rel}/"), proof)?;
                if proof.unknown.len() == before {
                    if path.join(LOCK).is_file() {
                        proof.files.push(path.join(LOCK));
                    }
                    proof.files.push(path.join(FILE_LIST));
                    proof.dirs.push(path);
                }
            } else if rec.dirs.contains(&rel) {
                walk(root, &path, shown, rec, proof)?;
                proof.dirs.push(path);
            } else {
                proof.unknown.push(format!("{shown}{rel}/"));
            }
        } else if meta.is_file() && (rec.temps.contains(&rel) || rec.proves(&rel, &path)?) {
            proof.files.push(path);
        } else if meta.is_file() && rec.files.contains_key(&rel) {
            proof
                .unknown
                .push(format!("{shown}{rel} (changed since icemelt wrote it)"));
        } else {
            proof.unknown.push(format!("{shown}{rel}"));
        }
    }
    Ok(())
}

fn list_names(names: &[String]) -> String {
    let mut s = names
        .iter()
        .take(8)
        .map(|n| format!("'{n}'"))
        .collect::<Vec<_>>()
        .join(", ");
    if names.len() > 8 {
        s += &format!(" and {} more", names.len() - 8);
    }
    s
}

/// Whether another process holds the lock of run directory `dir`.
fn lock_is_held(dir: &Path) -> bool {
    let Ok(f) = File::open(dir.join(LOCK)) else {
        return false;
    };
    match f.try_lock() {
        Ok(()) => {
            let _ = f.unlock();
            false
        }
        Err(_) => true,
    }
}

fn lock_pid(dir: &Path) -> String {
    std::fs::read_to_string(dir.join(LOCK))
        .ok()
        .and_then(|s| s.trim().parse::<u32>().ok())
        .map(|p| format!("pid {p}"))
        .unwrap_or_else(|| "pid unknown".into())
}

/// The advisory lock of a run directory, held until drop.
#[derive(Debug)]
struct Lock {
    file: File,
    path: PathBuf,
    /// Whether dropping the lock deletes the lock file (not for a stale lock file found and
    /// left as it was when the run is refused).
    remove: bool,
}

#[cfg(unix)]
fn same_file(a: &std::fs::Metadata, b: &std::fs::Metadata) -> bool {
    use std::os::unix::fs::MetadataExt;
    a.dev() == b.dev() && a.ino() == b.ino()
}

#[cfg(not(unix))]
fn same_file(_: &std::fs::Metadata, _: &std::fs::Metadata) -> bool {
    true
}

impl Lock {
    /// Takes the lock of `dir`, or says which process holds it.
    fn take(dir: &Path) -> Result<Lock, Error> {
        let path = dir.join(LOCK);
        let refuse = |message: String| Error::Output {
            path: dir.to_path_buf(),
            message,
        };
        // The lock file is deleted when its run ends; a process that locked a file just
        // deleted tries again on the new one.
        for _ in 0..16 {
            let file = std::fs::OpenOptions::new()
                .read(true)
                .write(true)
                .create(true)
                .truncate(false)
                .open(&path)
                .map_err(|e| refuse(format!("cannot create the lock file {LOCK}: {e}")))?;
            match file.try_lock() {
                Ok(()) => {}
                Err(std::fs::TryLockError::WouldBlock) => {
                    return Err(refuse(format!(
                        "another icemelt run ({}) is writing to this directory; wait for it to finish or choose another --out",
                        lock_pid(dir)
                    )))
                }
                Err(std::fs::TryLockError::Error(e)) => {
                    return Err(refuse(format!("cannot lock {LOCK}: {e}")))
                }
            }
            let still = match (file.metadata(), std::fs::symlink_metadata(&path)) {
                (Ok(a), Ok(b)) => same_file(&a, &b),
                _ => false,
            };
            if !still {
                continue;
            }
            let mut lock = Lock {
                file,
                path,
                remove: true,
            };
            lock.file
                .set_len(0)
                .and_then(|_| writeln!(lock.file, "{}", std::process::id()))
                .map_err(|e| refuse(format!("cannot write the lock file {LOCK}: {e}")))?;
            return Ok(lock);
        }
        Err(refuse(format!(
            "the lock file {LOCK} keeps being replaced; is another icemelt run starting here?"
        )))
    }
}

impl Drop for Lock {
    fn drop(&mut self) {
        // Delete the file while still holding the lock (a waiting process then finds it
        // gone and starts over), and only if it is still ours.
        if let (Ok(a), Ok(b)) = (self.file.metadata(), std::fs::symlink_metadata(&self.path)) {
            if self.remove && same_file(&a, &b) {
                let _ = std::fs::remove_file(&self.path);
            }
        }
        let _ = self.file.unlock();
    }
}

#[derive(Debug)]
struct State {
    log: File,
    /// Versions this process knows of each file it wrote (for overwrite proofs).
    known: BTreeMap<String, (u64, String)>,
}

/// A run directory: every write of a run goes through it. See the [module docs](self).
#[derive(Debug)]
pub struct RunDir {
    root: PathBuf,
    state: Mutex<State>,
    lock: Option<Lock>,
}

impl RunDir {
    /// Makes `dir` the run directory of a new run: creates it, or proves that everything in
    /// it was written by an earlier icemelt run and deletes exactly that; takes its lock and
    /// starts a fresh file list. Refused (exit 2) where anything unproved is present or
    /// another run holds the directory.
    pub fn claim(dir: &Path) -> Result<Arc<RunDir>, Error> {
        let refuse = |message: String| Error::Output {
            path: dir.to_path_buf(),
            message,
        };
        if dir.exists() || dir.symlink_metadata().is_ok() {
            let meta = std::fs::metadata(dir).map_err(|e| refuse(format!("cannot read: {e}")))?;
            if !meta.is_dir() {
                return Err(refuse(
                    "exists and is not a directory; choose another --out".into(),
                ));
            }
            let mut entries =
                std::fs::read_dir(dir).map_err(|e| refuse(format!("cannot read: {e}")))?;
            if entries.next().is_some() && !dir.join(FILE_LIST).is_file() {
                let what = if dir.join("manifest.json").is_file() {
                    format!("has no icemelt file list ({FILE_LIST}); its manifest.json may be an older icemelt's, but icemelt deletes only files it can prove it wrote: delete the directory yourself or choose another --out")
                } else {
                    format!("is not empty and holds no icemelt run (no {FILE_LIST}); icemelt deletes only files it can prove it wrote: choose another --out, or an empty or new directory")
                };
                return Err(refuse(what));
            }
        } else {
            std::fs::create_dir_all(dir)
                .map_err(|e| refuse(format!("cannot create the run directory: {e}")))?;
        }
        let had_lock = dir.join(LOCK).exists();
        let lock = Lock::take(dir)?;
        let fail = |mut lock: Lock, e: Error| {
            // A stale lock file of an earlier run is left as it was found.
            lock.remove = !had_lock;
            drop(lock);
            e
        };
        if dir.join(FILE_LIST).is_file() {
            let mut proof = Proof::default();
            let proved = Recorded::read(&dir.join(FILE_LIST))
                .and_then(|rec| walk(dir, dir, "", &rec, &mut proof));
            if let Err(e) = proved {
                return Err(fail(
                    lock,
                    refuse(format!("cannot check the earlier run's files: {e}")),
                ));
            }
            if !proof.live.is_empty() {
                return Err(fail(
                    lock,
                    refuse(format!(
                        "another icemelt run is writing to {} inside it; wait for it to finish or choose another --out",
                        list_names(&proof.live)
                    )),
                ));
            }
            if !proof.unknown.is_empty() {
                return Err(fail(
                    lock,
                    refuse(format!(
                        "holds {} that no earlier icemelt run here wrote: {}; icemelt deletes only files it can prove it wrote (listed in {FILE_LIST}), so move them away or choose another --out",
                        if proof.unknown.len() == 1 { "an entry" } else { "entries" },
                        list_names(&proof.unknown)
                    )),
                ));
            }
            for f in &proof.files {
                std::fs::remove_file(f).map_err(|e| {
                    refuse(format!(
                        "cannot delete the earlier run's {}: {e}",
                        f.display()
                    ))
                })?;
            }
            // Deepest first: `walk` lists a directory after its contents.
            for d in &proof.dirs {
                std::fs::remove_dir(d).map_err(|e| {
                    refuse(format!(
                        "cannot remove the earlier run's directory {}: {e}",
                        d.display()
                    ))
                })?;
            }
        }
        Self::with_list(dir, lock, true)
    }

    /// Reopens the run directory of an unfinished run (`--resume`): takes its lock and
    /// continues its file list. Refused where the directory has no file list or another run
    /// holds it.
    pub fn reopen(dir: &Path) -> Result<Arc<RunDir>, Error> {
        if !dir.join(FILE_LIST).is_file() {
            return Err(Error::Output {
                path: dir.to_path_buf(),
                message: format!(
                    "has no {FILE_LIST}: it is not the run directory of this icemelt version"
                ),
            });
        }
        Self::open(dir)
    }

    /// Opens `dir` for writing without clearing it (a study's results beside its shards'
    /// directories): created if missing, locked, its file list continued or started.
    /// Entries already there stay; a file is overwritten only where the list proves it.
    pub fn keep(dir: &Path) -> Result<Arc<RunDir>, Error> {
        std::fs::create_dir_all(dir).map_err(|e| Error::Output {
            path: dir.to_path_buf(),
            message: format!("cannot create the directory: {e}"),
        })?;
        Self::open(dir)
    }

    fn open(dir: &Path) -> Result<Arc<RunDir>, Error> {
        let lock = Lock::take(dir)?;
        // What an earlier process wrote is proved against the list on overwrite.
        Self::with_list(dir, lock, !dir.join(FILE_LIST).is_file())
    }

    /// The run directory `dir`, locked by `lock`, with its file list started afresh (`fresh`)
    /// or continued.
    fn with_list(dir: &Path, lock: Lock, fresh: bool) -> Result<Arc<RunDir>, Error> {
        let refuse = |e: std::io::Error| Error::Output {
            path: dir.to_path_buf(),
            message: format!("cannot write in the run directory: {e}"),
        };
        let list = dir.join(FILE_LIST);
        if fresh {
            crate::atomic::write_atomic(&list, format!("{HEADER}\n").as_bytes()).map_err(refuse)?;
        }
        let log = std::fs::OpenOptions::new()
            .append(true)
            .open(&list)
            .map_err(refuse)?;
        Ok(Arc::new(RunDir {
            root: dir.to_path_buf(),
            state: Mutex::new(State {
                log,
                known: BTreeMap::new(),
            }),
            lock: Some(lock),
        }))
    }

    /// The directory.
    pub fn path(&self) -> &Path {
        &self.root
    }

    fn rel(&self, path: &Path) -> std::io::Result<String> {
        let rel = path.strip_prefix(&self.root).map_err(|_| {
            std::io::Error::other(format!(
                "{} is outside the run directory {}",
                path.display(),
                self.root.display()
            ))
        })?;
        if rel.as_os_str().is_empty()
            || rel.components().any(|c| !matches!(c, Component::Normal(_)))
        {
            return Err(std::io::Error::other(format!(
                "{} is not a file path inside the run directory",
                path.display()
            )));
        }
        let s = rel_string(rel);
        if s.contains('\n') || s == FILE_LIST || s == LOCK {
            return Err(std::io::Error::other(format!(
                "{}: a name the run directory cannot record",
                path.display()
            )));
        }
        Ok(s)
    }

    fn log(state: &mut State, line: &str) -> std::io::Result<()> {
        state.log.write_all(format!("{line}\n").as_bytes())
    }

    /// Proves that an existing file at `path` (about to be overwritten or deleted) is one a
    /// run wrote here.
    fn prove_existing(&self, state: &State, rel: &str, path: &Path) -> std::io::Result<()> {
        let Ok(meta) = std::fs::symlink_metadata(path) else {
            return Ok(());
        };
        if meta.is_file() {
            let got = sha256_file(path)?;
            if state.known.get(rel) == Some(&got) {
                return Ok(());
            }
            let rec = Recorded::read(&self.root.join(FILE_LIST))?;
            if rec.files.get(rel).is_some_and(|v| v.contains(&got)) {
                return Ok(());
            }
        }
        Err(std::io::Error::other(format!(
            "{} was not written by this run (or was changed since); icemelt overwrites only files it can prove it wrote",
            path.display()
        )))
    }

    /// Writes `bytes` to `path` (inside the run directory) whole or not at all: recorded in
    /// the file list, then written to a temporary file and renamed over `path`. An existing
    /// file there must be one this run directory's list proves.
    pub fn write(&self, path: &Path, bytes: &[u8]) -> std::io::Result<()> {
        let rel = self.rel(path)?;
        let mut state = self.state.lock().unwrap_or_else(|e| e.into_inner());
        self.prove_existing(&state, &rel, path)?;
        let name = path
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default();
        let tmp = path.with_file_name(format!(".{name}.{}.tmp", std::process::id()));
        let tmp_rel = self.rel(&tmp)?;
        let sha = sha256_bytes(bytes);
        Self::log(&mut state, &format!("T {tmp_rel}"))?;
        Self::log(&mut state, &format!("F {} {sha} {rel}", bytes.len()))?;
        let result = (|| {
            let mut f = File::create(&tmp)?;
            f.write_all(bytes)?;
            f.sync_data()?;
            std::fs::rename(&tmp, path)
        })();
        if result.is_err() {
            let _ = std::fs::remove_file(&tmp);
        } else {
            state.known.insert(rel, (bytes.len() as u64, sha));
        }
        result
    }

    /// Records the version a file will have after an append of this run (`len` bytes in
    /// all, SHA-256 `sha`), before the append is made.
    pub fn record_version(&self, path: &Path, len: u64, sha: &str) -> std::io::Result<()> {
        let rel = self.rel(path)?;
        let mut state = self.state.lock().unwrap_or_else(|e| e.into_inner());
        Self::log(&mut state, &format!("F {len} {sha} {rel}"))?;
        state.known.insert(rel, (len, sha.to_string()));
        Ok(())
    }

    /// Creates directory `path` (and its parents inside the run directory), recording each.
    pub fn create_dir(&self, path: &Path) -> std::io::Result<()> {
        let rel = self.rel(path)?;
        let mut state = self.state.lock().unwrap_or_else(|e| e.into_inner());
        let mut acc = String::new();
        for part in rel.split('/') {
            if !acc.is_empty() {
                acc.push('/');
            }
            acc.push_str(part);
            let p = self.root.join(&acc);
            if !p.is_dir() {
                Self::log(&mut state, &format!("D {acc}"))?;
                std::fs::create_dir(&p)?;
            }
        }
        Ok(())
    }

    /// Makes `path`, a directory directly inside this one, the run directory of a nested run
    /// (recorded, so a later claim of this directory proves it by its own list).
    pub fn claim_nested(&self, path: &Path) -> Result<Arc<RunDir>, Error> {
        let rel = self.rel(path).map_err(|e| Error::Output {
            path: path.to_path_buf(),
            message: e.to_string(),
        })?;
        {
            let mut state = self.state.lock().unwrap_or_else(|e| e.into_inner());
            Self::log(&mut state, &format!("R {rel}")).map_err(|source| Error::Io {
                path: self.root.join(FILE_LIST),
                source,
            })?;
        }
        RunDir::claim(path)
    }

    /// Deletes `path`, a file this run wrote (proved first).
    pub fn remove(&self, path: &Path) -> std::io::Result<()> {
        let rel = self.rel(path)?;
        let state = self.state.lock().unwrap_or_else(|e| e.into_inner());
        if !path.exists() {
            return Ok(());
        }
        self.prove_existing(&state, &rel, path)?;
        std::fs::remove_file(path)
    }

    /// Deletes everything this run directory's list proves, the list and the lock, and the
    /// directory itself if that leaves it empty (a benchmark's scratch directory).
    pub fn remove_all(self: Arc<Self>) -> Result<(), Error> {
        let root = self.root.clone();
        let mut proof = Proof::default();
        let refuse = |message: String| Error::Output {
            path: root.clone(),
            message,
        };
        Recorded::read(&root.join(FILE_LIST))
            .and_then(|rec| walk(&root, &root, "", &rec, &mut proof))
            .map_err(|e| refuse(format!("cannot check the run's files: {e}")))?;
        for f in &proof.files {
            let _ = std::fs::remove_file(f);
        }
        for d in &proof.dirs {
            let _ = std::fs::remove_dir(d);
        }
        if proof.unknown.is_empty() {
            let _ = std::fs::remove_file(root.join(FILE_LIST));
        }
        drop(self);
        let _ = std::fs::remove_dir(&root);
        Ok(())
    }
}

impl Drop for RunDir {
    fn drop(&mut self) {
        let _ = self.state.lock().map(|mut s| s.log.flush());
        self.lock.take();
    }
}
