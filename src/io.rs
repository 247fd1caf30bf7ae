//! File helpers shared by every writer of the crate.

use std::io::Write;
use std::path::Path;

use crate::error::{Error, Result};

/// The FNV-1a hash's initial state.
pub(crate) const FNV_OFFSET: u64 = 0xcbf29ce484222325;

/// FNV-1a of `bytes` from the state `h` ([`FNV_OFFSET`], or a seeded one): a hash that is
/// stable across platforms and Rust versions (unlike `DefaultHasher`), for seeds and file keys.
pub(crate) fn fnv1a(mut h: u64, bytes: impl IntoIterator<Item = u8>) -> u64 {
    for b in bytes {
        h ^= b as u64;
        h = h.wrapping_mul(0x100000001b3);
    }
    h
}

/// A text file's contents (a pairs or list file): UTF-8, with a leading byte-order mark
/// dropped (editors on Windows write one; it would otherwise stick to the first name).
pub fn read_text(path: &Path) -> Result<String> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    let text = String::from_utf8(bytes).map_err(|e| {
        Error::InvalidInput(format!(
            "{} is not a text file (not UTF-8 at byte {})",
            path.display(),
            e.utf8_error().valid_up_to()
        ))
    })?;
    Ok(match text.strip_prefix('\u{feff}') {
        Some(rest) => rest.to_string(),
        None => text,
    })
}

/// The lines of an hloc pairs file (`NAME0 NAME1` per line; blank lines and `#` comments
/// skipped), as (line number, first name, second name): the one grammar of every command that
/// reads one. A line with another number of fields is refused, naming the file and line.
pub fn read_name_pairs(path: &Path, what: &str) -> Result<Vec<(usize, String, String)>> {
    let text = read_text(path)?;
    let mut out = Vec::new();
    for (ln, line) in text.lines().enumerate() {
        let line = line.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let f: Vec<&str> = line.split_whitespace().collect();
        if f.len() != 2 {
            return Err(Error::InvalidInput(format!(
                "{} line {}: a pair is {what}, two names, not {} fields",
                path.display(),
                ln + 1,
                f.len()
            )));
        }
        out.push((ln + 1, f[0].to_string(), f[1].to_string()));
    }
    Ok(out)
}

/// A fingerprint of `bytes` for records of what a result depends on (a weights file, an
/// image's features): FNV-1a's step over 8-byte words (then the remaining bytes), as 16 hex
/// digits. Stable across platforms and versions; not a cryptographic hash.
pub fn content_hash(bytes: &[u8]) -> String {
    let mut h = ContentHasher::new(bytes.len());
    h.update(bytes);
    h.finish()
}

/// [`content_hash`] of bytes given piece by piece (their total length known first), without
/// gathering them.
pub struct ContentHasher {
    h: u64,
    /// The bytes of a word not complete yet.
    pending: [u8; 8],
    npending: usize,
}

impl ContentHasher {
    pub fn new(total_len: usize) -> Self {
        Self {
            h: FNV_OFFSET ^ total_len as u64,
            pending: [0; 8],
            npending: 0,
        }
    }

    pub fn update(&mut self, mut bytes: &[u8]) {
        if self.npending > 0 {
            let take = (8 - self.npending).min(bytes.len());
            self.pending[self.npending..self.npending + take].copy_from_slice(&bytes[..take]);
            self.npending += take;
            bytes = &bytes[take..];
            if self.npending < 8 {
                return;
            }
            self.word(self.pending);
            self.npending = 0;
        }
        let words = bytes.chunks_exact(8);
        let rest = words.remainder();
        for w in words {
            self.word(w.try_into().expect("8 bytes"));
        }
        self.pending[..rest.len()].copy_from_slice(rest);
        self.npending = rest.len();
    }

    fn word(&mut self, w: [u8; 8]) {
        self.h ^= u64::from_le_bytes(w);
        self.h = self.h.wrapping_mul(0x100000001b3).rotate_left(29);
    }

    pub fn finish(self) -> String {
        let rest = &self.pending[..self.npending];
        format!("{:016x}", fnv1a(self.h, rest.iter().copied()))
    }
}

thread_local! {
    static QUIET_PANICS: std::cell::Cell<bool> = const { std::cell::Cell::new(false) };
}

/// Runs third-party parsing code that may panic on hostile input (candle's pickle reader indexes
/// tuples without checking their length) and turns a panic into an error message, without the
/// panic's report on stderr: a bad file is the user's error, never a crash of the tool.
pub(crate) fn catch_panics<T>(f: impl FnOnce() -> T) -> std::result::Result<T, String> {
    static HOOK: std::sync::Once = std::sync::Once::new();
    HOOK.call_once(|| {
        let previous = std::panic::take_hook();
        std::panic::set_hook(Box::new(move |info| {
            if !QUIET_PANICS.with(|q| q.get()) {
                previous(info);
            }
        }));
    });
    let was = QUIET_PANICS.with(|q| q.replace(true));
    let r = std::panic::catch_unwind(std::panic::AssertUnwindSafe(f));
    QUIET_PANICS.with(|q| q.set(was));
    r.map_err(|payload| {
        payload
            .downcast_ref::<String>()
            .cloned()
            .or_else(|| payload.downcast_ref::<&str>().map(|s| s.to_string()))
            .unwrap_or_else(|| "the parser failed".into())
    })
}

/// This machine's name as temporary file names carry it (letters, digits, `-` and `.` only),
/// so that a folder shared by several machines (a cluster's network file system) never has
/// one machine remove another's live temporary file.
fn host_tag() -> &'static str {
    static HOST: std::sync::OnceLock<String> = std::sync::OnceLock::new();
    HOST.get_or_init(|| {
        let raw = std::fs::read_to_string("/proc/sys/kernel/hostname")
            .or_else(|_| std::fs::read_to_string("/etc/hostname"))
            .or_else(|_| std::env::var("HOSTNAME").map_err(std::io::Error::other))
            .unwrap_or_default();
        let tag: String = raw
            .trim()
            .chars()
            .filter(|c| c.is_ascii_alphanumeric() || *c == '-' || *c == '.')
            .take(64)
            .collect();
        if tag.is_empty() { "host".into() } else { tag }
    })
}

/// A tag unique to this process, this call and this machine, `<pid>-<n>@<host>`: what the
/// names of temporary files and writer claims carry, so that [`gone_here`] can tell a killed
/// writer's from a live one's.
fn writer_tag() -> String {
    static SEQ: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);
    format!(
        "{}-{}@{}",
        std::process::id(),
        SEQ.fetch_add(1, std::sync::atomic::Ordering::Relaxed),
        host_tag()
    )
}

/// Whether the writer of a [`writer_tag`] (`host` empty: no host named, taken for this
/// machine's by `default_here`) was a process of this machine that is gone (Linux, where
/// `/proc` says which processes live). Another machine's writers cannot be seen: never gone.
fn gone_here(tag: &str, default_here: bool) -> bool {
    let (proc, host) = match tag.split_once('@') {
        Some(p) => p,
        None if default_here => (tag, host_tag()),
        None => return false,
    };
    // SQLite's journal of a temporary database carries a suffix.
    let host = ["-journal", "-wal", "-shm"]
        .iter()
        .fold(host, |h, s| h.strip_suffix(s).unwrap_or(h));
    let pid = proc.split('-').next().and_then(|p| p.parse::<u32>().ok());
    host == host_tag()
        && Path::new("/proc/self").exists()
        && pid
            .is_some_and(|p| p != std::process::id() && !Path::new(&format!("/proc/{p}")).exists())
}

/// Writes `bytes` to `path` atomically: a temporary file in the same folder is written, synced
/// and renamed over `path`, so a reader never sees a half-written file and an interrupted write
/// leaves the old file intact. The temporary name, `.<name>.tmp<pid>-<n>@<host>`, is unique
/// to this write (threads of one process, and processes of several machines, may write the same
/// file at once: each renames a whole file).
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    let tmp = temp_path(path)?;
    let result = (|| {
        let mut f = std::fs::File::create_new(&tmp)?;
        f.write_all(bytes)?;
        f.sync_all()?;
        std::fs::rename(&tmp, path)
    })();
    if let Err(e) = result {
        let _ = std::fs::remove_file(&tmp);
        return Err(Error::io(path, e));
    }
    Ok(())
}

/// Whether `a` and `b` name one file (the same path, a symbolic link to it, or a hard link:
/// the same device and inode). A path that does not exist is no file.
pub fn same_file(a: &Path, b: &Path) -> bool {
    match (std::fs::metadata(a), std::fs::metadata(b)) {
        (Ok(x), Ok(y)) => {
            #[cfg(unix)]
            {
                use std::os::unix::fs::MetadataExt;
                x.dev() == y.dev() && x.ino() == y.ino()
            }
            #[cfg(not(unix))]
            {
                let _ = (x, y);
                matches!((a.canonicalize(), b.canonicalize()), (Ok(p), Ok(q)) if p == q)
            }
        }
        _ => false,
    }
}

/// Checks an output file before any work is done, so that nothing of the user's is lost:
/// refused when it is a folder, when its folder does not exist, when it is one of the
/// command's `inputs`, and when it exists but is not `ours` (a file this library wrote, by
/// its contents) unless `overwrite`. `option` names the output in messages (`out`, `viz`).
pub fn check_output(
    out: &Path,
    option: &str,
    inputs: &[&Path],
    overwrite: bool,
    ours: impl Fn(&Path) -> bool,
) -> Result<()> {
    if out.is_dir() {
        return Err(Error::InvalidInput(format!(
            "option `{option}` {} is a folder; give a file name",
            out.display()
        )));
    }
    let parent = match out.parent() {
        Some(p) if !p.as_os_str().is_empty() => p,
        _ => Path::new("."),
    };
    if !parent.is_dir() {
        return Err(Error::InvalidInput(format!(
            "option `{option}` {}: the folder {} does not exist",
            out.display(),
            parent.display()
        )));
    }
    if let Some(i) = inputs.iter().find(|i| same_file(out, i)) {
        return Err(Error::InvalidInput(format!(
            "option `{option}` {} is an input ({}); choose another output file",
            out.display(),
            i.display()
        )));
    }
    if out.exists() && !overwrite && !ours(out) {
        return Err(Error::InvalidInput(format!(
            "option `{option}` {} exists and was not written by clustergnn; choose another \
             output file, or set option `overwrite` to replace it",
            out.display()
        )));
    }
    Ok(())
}

/// The PNG text chunk that says who wrote a picture (`Software` = `clustergnn`).
const PNG_MARK: &[u8] = b"tEXtSoftware\0clustergnn";

/// `png` with a `Software: clustergnn` text chunk after its header chunk, so that a rerun
/// knows the picture for its own ([`is_our_png`]).
pub fn mark_png(png: Vec<u8>) -> Vec<u8> {
    // Signature (8 bytes), then IHDR: length 13, type, data, CRC = 25 bytes.
    const AFTER_IHDR: usize = 8 + 25;
    if png.len() < AFTER_IHDR || &png[12..16] != b"IHDR" {
        return png;
    }
    let data = &PNG_MARK[4..];
    let mut chunk = Vec::with_capacity(12 + data.len());
    chunk.extend((data.len() as u32).to_be_bytes());
    chunk.extend(PNG_MARK);
    chunk.extend(crc32(PNG_MARK).to_be_bytes());
    let mut out = png;
    out.splice(AFTER_IHDR..AFTER_IHDR, chunk);
    out
}

/// Whether the file at `path` is a PNG that [`mark_png`] marked.
pub fn is_our_png(path: &Path) -> bool {
    let mut head = [0u8; 8 + 25 + 4 + PNG_MARK.len()];
    std::fs::File::open(path)
        .and_then(|mut f| std::io::Read::read_exact(&mut f, &mut head))
        .is_ok()
        && &head[..8] == b"\x89PNG\r\n\x1a\n"
        && &head[8 + 25 + 4..] == PNG_MARK
}

/// CRC-32 (ISO-HDLC, PNG's) of `bytes`.
fn crc32(bytes: &[u8]) -> u32 {
    let mut c = 0xffff_ffffu32;
    for &b in bytes {
        c ^= b as u32;
        for _ in 0..8 {
            c = if c & 1 == 1 {
                0xedb8_8320 ^ (c >> 1)
            } else {
                c >> 1
            };
        }
    }
    !c
}

/// A claim on an output folder by one run with its settings: runs whose settings agree (the
/// shards of one job, its extraction and matching tasks) may write the folder together; a run
/// whose settings differ from a live one's in any key both name is refused, so that no folder
/// ends with results of two settings mixed. The claim is a file `.writer-<pid>-<n>@<host>`
/// holding the settings as JSON; dropping the lock removes it, and a killed run's claim (its
/// process gone, on this machine) is removed by the next run.
#[derive(Debug)]
pub struct WriterLock {
    path: std::path::PathBuf,
}

impl WriterLock {
    /// Claims `dir` (created if needed) for a run with `settings`: (key, value) pairs whose
    /// values differ when results would.
    pub fn acquire(dir: &Path, settings: &[(&str, &str)]) -> Result<WriterLock> {
        std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
        let name = format!(".writer-{}", writer_tag());
        let path = dir.join(&name);
        let mine: std::collections::BTreeMap<&str, &str> = settings.iter().copied().collect();
        write_atomic(&path, &serde_json::to_vec(&mine).expect("serializes"))?;
        let lock = WriterLock { path };
        let entries = std::fs::read_dir(dir).map_err(|e| Error::io(dir, e))?;
        for e in entries.filter_map(|e| e.ok()) {
            let other = e.file_name().to_string_lossy().to_string();
            let Some(tag) = other.strip_prefix(".writer-") else {
                continue;
            };
            if other == name {
                continue;
            }
            if gone_here(tag, false) {
                let _ = std::fs::remove_file(e.path());
                continue;
            }
            let theirs: std::collections::BTreeMap<String, String> = std::fs::read(e.path())
                .ok()
                .and_then(|b| serde_json::from_slice(&b).ok())
                .unwrap_or_default();
            let differs = theirs
                .iter()
                .find(|(k, v)| mine.get(k.as_str()).is_some_and(|m| m != v));
            if let Some((key, _)) = differs {
                let (pid, host) = tag.split_once('@').unwrap_or((tag, ""));
                return Err(Error::InvalidInput(format!(
                    "{} is being written by another run with other {key} settings (process {} \
                     on {}); wait for it, or give another output folder",
                    dir.display(),
                    pid.split('-').next().unwrap_or("?"),
                    if host.is_empty() { "?" } else { host },
                )));
            }
        }
        Ok(lock)
    }
}

impl Drop for WriterLock {
    fn drop(&mut self) {
        let _ = std::fs::remove_file(&self.path);
    }
}

/// A temporary path beside `path`, unique to this process and call and named as
/// [`remove_stale_temps`] knows them: `.<name>.tmp<pid>-<n>@<host>`. A writer that cannot use
/// [`write_atomic`] (a database written in place) writes there, then renames.
pub fn temp_path(path: &Path) -> Result<std::path::PathBuf> {
    let dir = match path.parent() {
        Some(p) if !p.as_os_str().is_empty() => p,
        _ => Path::new("."),
    };
    let file_name = path
        .file_name()
        .ok_or_else(|| Error::InvalidInput(format!("{} is not a file path", path.display())))?;
    Ok(dir.join(format!(
        ".{}.tmp{}",
        file_name.to_string_lossy(),
        writer_tag()
    )))
}

/// Removes the temporary files that [`write_atomic`] left in `dir` when its process was killed
/// (`.<name>.tmp<pid>...` of this machine whose process is gone; on Linux, where `/proc` says
/// which processes live). A live process's temporary file is left alone, so sharded jobs that
/// share a folder do not disturb each other, and so is every other machine's (its processes
/// cannot be seen from here). Returns how many were removed.
pub fn remove_stale_temps(dir: &Path) -> usize {
    remove_stale(dir, "")
}

/// [`remove_stale_temps`] for the temporary files of one file only (`.<name>.tmp...` beside
/// it), for outputs that sit in a folder of the user's, where other files are not ours.
pub fn remove_stale_temps_of(file: &Path) -> usize {
    let dir = match file.parent() {
        Some(p) if !p.as_os_str().is_empty() => p,
        _ => Path::new("."),
    };
    match file.file_name() {
        Some(n) => remove_stale(dir, &format!(".{}.tmp", n.to_string_lossy())),
        None => 0,
    }
}

/// The stale temporary files of `dir` whose names start with `prefix`.
fn remove_stale(dir: &Path, prefix: &str) -> usize {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return 0;
    };
    if !Path::new("/proc/self").exists() {
        return 0;
    }
    let mut removed = 0;
    for e in entries.filter_map(|e| e.ok()) {
        let name = e.file_name().to_string_lossy().to_string();
        if !name.starts_with(prefix) {
            continue;
        }
        let Some(tag) = name
            .strip_prefix('.')
            .and_then(|n| n.rsplit_once(".tmp"))
            .map(|(_, tag)| tag)
        else {
            continue;
        };
        // A `writer_tag`, or the older `<pid>` alone (this machine's).
        if gone_here(tag, true) && std::fs::remove_file(e.path()).is_ok() {
            removed += 1;
        }
    }
    removed
}

/// Image files of a folder (by extension), sorted by name, as names relative to the folder.
pub fn list_images(dir: &Path) -> Result<Vec<String>> {
    let exts = [
        "png", "jpg", "jpeg", "ppm", "pgm", "bmp", "tif", "tiff", "webp",
    ];
    let mut names: Vec<String> = std::fs::read_dir(dir)
        .map_err(|e| Error::io(dir, e))?
        .filter_map(|e| e.ok())
        .filter(|e| e.path().is_file())
        .filter(|e| {
            e.path()
                .extension()
                .is_some_and(|x| exts.contains(&x.to_string_lossy().to_lowercase().as_str()))
        })
        .map(|e| e.file_name().to_string_lossy().to_string())
        .collect();
    names.sort();
    if names.is_empty() {
        return Err(Error::InvalidInput(format!(
            "{} holds no images",
            dir.display()
        )));
    }
    Ok(names)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_streamed_hash_is_the_hash_of_the_whole() {
        // The definition, on all the bytes at once.
        let whole = |bytes: &[u8]| {
            let mut h = FNV_OFFSET ^ bytes.len() as u64;
            let words = bytes.chunks_exact(8);
            let rest = words.remainder();
            for w in words {
                h ^= u64::from_le_bytes(w.try_into().unwrap());
                h = h.wrapping_mul(0x100000001b3).rotate_left(29);
            }
            format!("{:016x}", fnv1a(h, rest.iter().copied()))
        };
        let bytes: Vec<u8> = (0..1000u32)
            .map(|i| (i.wrapping_mul(2_654_435_761) >> 13) as u8)
            .collect();
        for n in [0, 1, 7, 8, 9, 15, 16, 999, 1000] {
            let b = &bytes[..n];
            assert_eq!(content_hash(b), whole(b));
            for cuts in [[0, 0], [1, 2], [3, 11], [5, 5], [7, 500]] {
                let (c0, c1) = (cuts[0].min(n), cuts[1].min(n));
                let mut h = ContentHasher::new(n);
                h.update(&b[..c0]);
                h.update(&b[c0..c1]);
                h.update(&b[c1..]);
                assert_eq!(h.finish(), whole(b), "{n} {cuts:?}");
            }
        }
        assert_ne!(content_hash(b"ab"), content_hash(b"ba"));
    }

    #[test]
    fn marked_pngs_keep_their_pixels_and_are_known_for_ours() {
        assert_eq!(crc32(b"123456789"), 0xcbf4_3926);
        let dir = std::env::temp_dir().join(format!("cgnn-io-png-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let img = image::RgbImage::from_fn(7, 5, |x, y| image::Rgb([x as u8 * 30, y as u8, 9]));
        let mut png = Vec::new();
        img.write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png)
            .unwrap();
        let (plain, marked) = (dir.join("plain.png"), dir.join("marked.png"));
        std::fs::write(&plain, &png).unwrap();
        std::fs::write(&marked, mark_png(png)).unwrap();
        // The png crate checks every chunk's CRC: the marked file decodes to the same pixels.
        let back = image::open(&marked).unwrap().to_rgb8();
        assert_eq!(back, img);
        assert!(is_our_png(&marked) && !is_our_png(&plain));
        assert!(!is_our_png(&dir.join("missing.png")));
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn outputs_over_inputs_folders_and_foreign_files_are_refused() {
        let dir = std::env::temp_dir().join(format!("cgnn-io-out-{}", std::process::id()));
        std::fs::remove_dir_all(&dir).ok();
        std::fs::create_dir_all(&dir).unwrap();
        let input = dir.join("a.png");
        std::fs::write(&input, b"pixels").unwrap();
        let link = dir.join("link.png");
        std::fs::hard_link(&input, &link).unwrap();
        let never = |_: &Path| false;
        let check = |out: &Path, overwrite: bool| {
            check_output(out, "out", &[&input], overwrite, never).map_err(|e| e.to_string())
        };
        // The input itself, a hard link to it, and the input through `..`: even with overwrite.
        for out in [input.clone(), link.clone(), dir.join("sub/../a.png")] {
            std::fs::create_dir_all(dir.join("sub")).unwrap();
            let e = check(&out, true).unwrap_err();
            assert!(e.contains("is an input"), "{e}");
        }
        let e = check(&dir, true).unwrap_err();
        assert!(e.contains("is a folder"), "{e}");
        let e = check(&dir.join("missing/x.json"), true).unwrap_err();
        assert!(e.contains("does not exist"), "{e}");
        // A file of the user's: only with overwrite; a new file or one of ours: always.
        let theirs = dir.join("notes.json");
        std::fs::write(&theirs, b"{}").unwrap();
        let e = check(&theirs, false).unwrap_err();
        assert!(
            e.contains("not written by clustergnn") && e.contains("overwrite"),
            "{e}"
        );
        assert!(check(&theirs, true).is_ok());
        assert!(check(&dir.join("new.json"), false).is_ok());
        assert!(check_output(&theirs, "out", &[&input], false, |_| true).is_ok());
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn writers_with_other_settings_are_refused_while_one_lives() {
        let dir = std::env::temp_dir().join(format!("cgnn-io-lock-{}", std::process::id()));
        std::fs::remove_dir_all(&dir).ok();
        let a = WriterLock::acquire(&dir, &[("features", "sift"), ("matcher", "nn")]).unwrap();
        // The same settings (another shard), or only some of them (an extraction task): fine.
        let b = WriterLock::acquire(&dir, &[("features", "sift"), ("matcher", "nn")]).unwrap();
        let c = WriterLock::acquire(&dir, &[("features", "sift")]).unwrap();
        let e = WriterLock::acquire(&dir, &[("features", "sift"), ("matcher", "lightglue")])
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("other matcher settings") && e.contains("another output folder"),
            "{e}"
        );
        let e = WriterLock::acquire(&dir, &[("features", "disk")])
            .unwrap_err()
            .to_string();
        assert!(e.contains("other features settings"), "{e}");
        // Refused claims leave nothing; the live ones are three files.
        let claims = || {
            std::fs::read_dir(&dir)
                .unwrap()
                .filter(|e| {
                    e.as_ref()
                        .unwrap()
                        .file_name()
                        .to_string_lossy()
                        .starts_with(".writer-")
                })
                .count()
        };
        assert_eq!(claims(), 3);
        drop((a, b, c));
        assert_eq!(claims(), 0);
        // A killed run's claim (its process is gone) does not block, and is removed.
        if Path::new("/proc/self").exists() {
            let dead = dir.join(format!(".writer-4000000000-0@{}", host_tag()));
            std::fs::write(&dead, br#"{"features":"disk"}"#).unwrap();
            let d = WriterLock::acquire(&dir, &[("features", "sift")]).unwrap();
            assert!(!dead.exists());
            drop(d);
        }
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn text_files_lose_their_byte_order_mark_and_must_be_utf8() {
        let dir = std::env::temp_dir().join(format!("cgnn-io-text-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join("pairs.txt");
        std::fs::write(&p, "\u{feff}a.png b.png\n").unwrap();
        assert_eq!(read_text(&p).unwrap(), "a.png b.png\n");
        std::fs::write(&p, b"a.png \xff\xfe b.png\n").unwrap();
        let e = read_text(&p).unwrap_err().to_string();
        assert!(e.contains("not a text file (not UTF-8 at byte 6)"), "{e}");
        assert!(content_hash(b"abcdefgh1") != content_hash(b"abcdefgh2"));
        assert!(content_hash(b"") != content_hash(b"\0"));
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn atomic_write_replaces_and_leaves_no_temp() {
        let dir = std::env::temp_dir().join(format!("cgnn-io-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join("a.txt");
        write_atomic(&p, b"one").unwrap();
        write_atomic(&p, b"two").unwrap();
        assert_eq!(std::fs::read(&p).unwrap(), b"two");
        assert_eq!(std::fs::read_dir(&dir).unwrap().count(), 1);
        // A dead process's temporary file is removed, a live one's (ours) is kept.
        // Another machine's is kept too: its processes cannot be seen from here.
        std::fs::write(dir.join(".x.json.tmp4000000000"), b"partial").unwrap();
        let dead_here = format!(".z.json.tmp4000000001-3@{}", host_tag());
        std::fs::write(dir.join(&dead_here), b"partial").unwrap();
        let elsewhere = dir.join(".w.json.tmp4000000002-0@another-machine");
        std::fs::write(&elsewhere, b"partial").unwrap();
        let mine = dir.join(format!(
            ".y.json.tmp{}-0@{}",
            std::process::id(),
            host_tag()
        ));
        std::fs::write(&mine, b"partial").unwrap();
        if Path::new("/proc/self").exists() {
            assert_eq!(remove_stale_temps(&dir), 2);
            assert!(mine.exists() && elsewhere.exists());
            assert!(!dir.join(&dead_here).exists());
        }
        std::fs::remove_file(&mine).unwrap();
        std::fs::remove_file(&elsewhere).unwrap();
        assert!(write_atomic(&dir.join("missing/x.txt"), b"x").is_err());
        // Threads writing one file at once: each renames a whole file of its own.
        let q = dir.join("shared.bin");
        std::thread::scope(|s| {
            for t in 0..8u8 {
                let q = &q;
                s.spawn(move || {
                    for _ in 0..20 {
                        write_atomic(q, &vec![t; 100_000]).unwrap();
                    }
                });
            }
        });
        let got = std::fs::read(&q).unwrap();
        assert!(got.len() == 100_000 && got.iter().all(|&b| b == got[0]));
        std::fs::remove_file(&q).unwrap();
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
