//! Reading files that users, LLMs, clients or compilers wrote (snippets, descriptors, configs,
//! run directories, checkpoints, saved findings, a compiler's output) without trusting their
//! size, their kind or where they point.
//!
//! Every such read goes through one of two doors:
//!
//! - [`read_file`]: a path a person named on the command line. Symbolic links in it are
//!   followed (the person chose them), but only a regular file is read.
//! - [`read_in`]: a file inside a directory the host owns the layout of (a run directory, a
//!   compiler's scratch directory). No component below the directory may be a symbolic link,
//!   so a planted link cannot lead the read out of the directory.
//!
//! Both open the file without blocking and without following a last link, check the *opened*
//! file's kind and size (so swapping the name after a check changes nothing), and read at most
//! `cap + 1` bytes, so a device, a FIFO, a sparse multi-gigabyte file or a file that keeps
//! growing all end in a typed [`ReadError`] within one system call's time.
//!
//! Parse errors of such files are a [`ParseError`]: the file, line and column, and serde's
//! description of what was expected, without what it quotes of the file's own bytes.

mod dir;
mod parse;

pub use dir::Dir;
pub use parse::{line_column, ParseError, MAX_ERROR_CHARS};

use std::fmt;
use std::fs::{File, Metadata};
use std::io::Read;
use std::os::fd::{FromRawFd, OwnedFd};
use std::os::unix::ffi::OsStrExt;
use std::os::unix::fs::{FileTypeExt, MetadataExt};
use std::path::Path;

/// Why a file was not read.
#[derive(Debug)]
pub enum ReadError {
    /// There is no such file.
    NotFound,
    /// The name is a symbolic link, which is not followed here.
    Link,
    /// The file is not a regular file; the field says what it is (`a directory`, `a FIFO`, …).
    NotRegular(&'static str),
    /// The file is larger than the cap for its kind.
    TooLarge {
        /// Its size in bytes.
        len: u64,
        /// The cap, bytes.
        cap: u64,
    },
    /// The file grew past the cap while it was read.
    Grew {
        /// The cap, bytes.
        cap: u64,
    },
    /// The file is not owned by the user that was to write it.
    Owner {
        /// The owner's uid.
        found: u32,
        /// The uid expected.
        expected: u32,
    },
    /// The file has more than one name (a hard link to something else).
    HardLink(u64),
    /// The file changed size while it was read (something still writes it).
    Changed,
    /// The file is not UTF-8 text.
    NotUtf8,
    /// The path is not a plain relative path below its directory (`..`, absolute, empty).
    BadPath,
    /// Any other I/O failure.
    Io(std::io::Error),
}

impl fmt::Display for ReadError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            ReadError::NotFound => f.write_str("no such file"),
            ReadError::Link => f.write_str("a symbolic link, which is not followed"),
            ReadError::NotRegular(what) => write!(f, "{what}, not a regular file"),
            ReadError::Grew { cap } => write!(f, "grew past {cap} bytes (the cap for this kind of file) while read"),
            ReadError::TooLarge { len, cap } => write!(f, "{len} bytes; at most {cap} for this kind of file"),
            ReadError::Owner { found, expected } => write!(f, "owned by uid {found}, not by uid {expected}"),
            ReadError::HardLink(n) => write!(f, "a file with {n} names (a hard link), not one of its own"),
            ReadError::Changed => f.write_str("a file that changed while it was read"),
            ReadError::NotUtf8 => f.write_str("not UTF-8 text"),
            ReadError::BadPath => f.write_str("not a plain path inside its directory"),
            ReadError::Io(e) => write!(f, "{}", plain_io(e)),
        }
    }
}

impl std::error::Error for ReadError {}

impl ReadError {
    /// Whether the file does not exist (the one failure callers often treat as "not yet").
    pub fn is_not_found(&self) -> bool {
        matches!(self, ReadError::NotFound)
    }

    fn from_io(e: std::io::Error) -> Self {
        match e.raw_os_error() {
            Some(libc::ENOENT) => ReadError::NotFound,
            // O_NOFOLLOW on a link gives ELOOP; O_DIRECTORY|O_NOFOLLOW on one gives ENOTDIR.
            Some(libc::ELOOP) => ReadError::Link,
            _ => ReadError::Io(e),
        }
    }
}

/// An I/O error's message without the `(os error N)` suffix.
fn plain_io(e: &std::io::Error) -> String {
    let s = e.to_string();
    match s.find(" (os error") {
        Some(i) => s[..i].to_string(),
        None => s,
    }
}

/// What else an opened file must satisfy besides being regular and within its cap.
#[derive(Debug, Clone, Copy, Default)]
pub struct Expect {
    /// The uid that must own the file.
    pub owner: Option<u32>,
    /// The file must have exactly one name (no hard link to a file elsewhere).
    pub single_link: bool,
    /// The file must not change size while it is read (nothing may still be writing it).
    pub settled: bool,
}

/// Reads `path`, a path a person named, when it is a regular file of at most `cap` bytes.
///
/// Symbolic links in `path` are followed; the opened file itself is checked, so a device
/// (`/dev/zero`), a pipe or a FIFO is refused without reading from it or waiting for a writer.
pub fn read_file(path: &Path, cap: u64) -> Result<Vec<u8>, ReadError> {
    let fd = open_at(libc::AT_FDCWD, path.as_os_str().as_bytes(), true)?;
    read_opened(File::from(fd), cap, Expect::default())
}

/// [`read_file`] as UTF-8 text.
pub fn read_file_text(path: &Path, cap: u64) -> Result<String, ReadError> {
    String::from_utf8(read_file(path, cap)?).map_err(|_| ReadError::NotUtf8)
}

/// Reads `rel`, a relative path inside `dir`, when no component of `rel` is a symbolic link
/// and the file is regular and at most `cap` bytes. `dir` itself may be reached through links
/// (the caller chose it).
pub fn read_in(dir: &Path, rel: impl AsRef<Path>, cap: u64) -> Result<Vec<u8>, ReadError> {
    read_in_expecting(dir, rel.as_ref(), cap, Expect::default())
}

/// [`read_in`] as UTF-8 text.
pub fn read_in_text(dir: &Path, rel: impl AsRef<Path>, cap: u64) -> Result<String, ReadError> {
    String::from_utf8(read_in(dir, rel, cap)?).map_err(|_| ReadError::NotUtf8)
}

/// [`read_in`] with further conditions on the file (its owner, a single name): for output a
/// less trusted process (a jailed compiler) left in a directory.
pub fn read_in_expecting(dir: &Path, rel: &Path, cap: u64, expect: Expect) -> Result<Vec<u8>, ReadError> {
    let file = open_in(dir, rel)?;
    read_opened(file, cap, expect)
}

/// Opens `rel` inside `dir` for reading with no symbolic link followed below `dir`, without
/// blocking on a FIFO; the caller checks what it opened (see [`read_opened`]).
pub fn open_in(dir: &Path, rel: &Path) -> Result<File, ReadError> {
    Dir::open(dir)?.open_file(rel)
}

/// Checks an opened file (regular, within `cap`, as `expect` says) and reads it, at most
/// `cap + 1` bytes whatever it claims.
pub fn read_opened(file: File, cap: u64, expect: Expect) -> Result<Vec<u8>, ReadError> {
    let meta = file.metadata().map_err(ReadError::Io)?;
    check(&meta, cap, expect)?;
    let mut bytes = Vec::with_capacity(meta.len().min(cap) as usize);
    file.take(cap + 1).read_to_end(&mut bytes).map_err(ReadError::Io)?;
    if bytes.len() as u64 > cap {
        return Err(ReadError::Grew { cap });
    }
    if expect.settled && bytes.len() as u64 != meta.len() {
        return Err(ReadError::Changed);
    }
    Ok(bytes)
}

fn check(meta: &Metadata, cap: u64, expect: Expect) -> Result<(), ReadError> {
    let t = meta.file_type();
    if !t.is_file() {
        let what = if t.is_dir() {
            "a directory"
        } else if t.is_fifo() {
            "a FIFO"
        } else if t.is_char_device() || t.is_block_device() {
            "a device"
        } else if t.is_socket() {
            "a socket"
        } else {
            "a special file"
        };
        return Err(ReadError::NotRegular(what));
    }
    if let Some(uid) = expect.owner.filter(|u| *u != meta.uid()) {
        return Err(ReadError::Owner { found: meta.uid(), expected: uid });
    }
    if expect.single_link && meta.nlink() != 1 {
        return Err(ReadError::HardLink(meta.nlink()));
    }
    if meta.len() > cap {
        return Err(ReadError::TooLarge { len: meta.len(), cap });
    }
    Ok(())
}

fn c_name(name: &[u8]) -> Result<std::ffi::CString, ReadError> {
    std::ffi::CString::new(name).map_err(|_| ReadError::BadPath)
}

/// `openat(at, name, O_RDONLY | O_NONBLOCK | O_NOCTTY | O_CLOEXEC [| O_NOFOLLOW])`.
fn open_at(at: libc::c_int, name: &[u8], follow: bool) -> Result<OwnedFd, ReadError> {
    let c = c_name(name)?;
    let mut flags = libc::O_RDONLY | libc::O_NONBLOCK | libc::O_NOCTTY | libc::O_CLOEXEC;
    if !follow {
        flags |= libc::O_NOFOLLOW;
    }
    // SAFETY: a valid C string and a directory descriptor (or AT_FDCWD) that outlives the call.
    let fd = unsafe { libc::openat(at, c.as_ptr(), flags) };
    if fd < 0 {
        return Err(ReadError::from_io(std::io::Error::last_os_error()));
    }
    // SAFETY: `fd` was just opened and is owned by nobody else.
    Ok(unsafe { OwnedFd::from_raw_fd(fd) })
}

/// Opens a directory below `at`; with `follow` false a symbolic link is refused.
fn open_dir(at: libc::c_int, name: &[u8], follow: bool) -> Result<OwnedFd, ReadError> {
    let c = c_name(name)?;
    let mut flags = libc::O_RDONLY | libc::O_DIRECTORY | libc::O_CLOEXEC;
    if !follow {
        flags |= libc::O_NOFOLLOW;
    }
    // SAFETY: as in `open_at`.
    let fd = unsafe { libc::openat(at, c.as_ptr(), flags) };
    if fd < 0 {
        let e = std::io::Error::last_os_error();
        return Err(match e.raw_os_error() {
            // ENOTDIR: a file, or (with O_NOFOLLOW) a link; tell them apart.
            Some(libc::ENOTDIR) if !follow => match lstat_at(at, &c) {
                Some(m) if m.file_type().is_symlink() => ReadError::Link,
                _ => ReadError::NotRegular("not a directory"),
            },
            Some(libc::ENOTDIR) => ReadError::NotRegular("not a directory"),
            _ => ReadError::from_io(e),
        });
    }
    // SAFETY: as in `open_at`.
    Ok(unsafe { OwnedFd::from_raw_fd(fd) })
}

fn lstat_at(at: libc::c_int, name: &std::ffi::CStr) -> Option<Metadata> {
    // Only used to word an error: a path relative to the process's directory is good enough
    // when `at` is AT_FDCWD, and /proc/self/fd/N names `at` otherwise.
    let base =
        if at == libc::AT_FDCWD { std::path::PathBuf::new() } else { Path::new("/proc/self/fd").join(at.to_string()) };
    std::fs::symlink_metadata(base.join(std::ffi::OsStr::from_bytes(name.to_bytes()))).ok()
}

/// Writes `bytes` to a new file beside `path` (permissions `mode`, less the umask) and renames
/// it into place: whatever stood at `path` (a link someone planted) is replaced, never
/// written through, and a reader never sees half a file.
pub fn write_replacing(path: &Path, bytes: &[u8], mode: u32) -> std::io::Result<()> {
    use std::io::Write;
    let name = path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    let tmp = path.with_file_name(format!(".{name}.{}.tmp", std::process::id()));
    let mut f = create_replacing(&tmp, mode)?;
    let written = f.write_all(bytes).and_then(|_| f.flush());
    drop(f);
    if let Err(e) = written.and_then(|_| std::fs::rename(&tmp, path)) {
        let _ = std::fs::remove_file(&tmp);
        return Err(e);
    }
    Ok(())
}

/// Creates `path` as a new, empty file for writing (permissions `mode`, less the umask),
/// removing first whatever stood at that name without following it: a planted link is
/// replaced, never written through.
pub fn create_replacing(path: &Path, mode: u32) -> std::io::Result<File> {
    use std::os::unix::fs::OpenOptionsExt;
    match std::fs::symlink_metadata(path) {
        Ok(m) if m.is_dir() => {
            return Err(std::io::Error::new(std::io::ErrorKind::IsADirectory, "a directory stands there"))
        }
        Ok(_) => std::fs::remove_file(path)?,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
        Err(e) => return Err(e),
    }
    std::fs::OpenOptions::new().write(true).create_new(true).mode(mode).custom_flags(libc::O_CLOEXEC).open(path)
}

/// Opens `path` for appending, creating it (permissions `mode`, less the umask); a symbolic
/// link or anything but a regular file at that name is refused, since an append would write
/// through it.
pub fn open_append(path: &Path, mode: u32) -> std::io::Result<File> {
    use std::io::{Error, ErrorKind};
    use std::os::unix::fs::OpenOptionsExt;
    let f = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .mode(mode)
        .custom_flags(libc::O_NOFOLLOW | libc::O_NONBLOCK | libc::O_CLOEXEC)
        .open(path)
        .map_err(|e| match e.raw_os_error() {
            Some(libc::ELOOP) => Error::new(ErrorKind::InvalidInput, "a symbolic link, which is not written through"),
            _ => e,
        })?;
    if !f.metadata()?.is_file() {
        return Err(Error::new(ErrorKind::InvalidInput, "not a regular file"));
    }
    Ok(f)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_regular_files_within_the_cap_are_read() {
        let dir = tempdir();
        let f = dir.join("a.txt");
        std::fs::write(&f, "hello").unwrap();
        assert_eq!(read_file(&f, 5).unwrap(), b"hello");
        assert!(read_file(&f, 4).unwrap_err().to_string().contains("at most 4"));
        assert!(read_file(&dir, 100).unwrap_err().to_string().contains("directory"));
        assert!(read_file(Path::new("/dev/zero"), 100).unwrap_err().to_string().contains("a device"));
        assert!(read_file(&dir.join("none"), 100).unwrap_err().is_not_found());
        std::fs::remove_dir_all(dir).unwrap();
    }

    #[test]
    fn inside_a_directory_no_link_is_followed_at_any_depth() {
        let dir = tempdir();
        std::fs::create_dir_all(dir.join("sub")).unwrap();
        std::fs::write(dir.join("sub/f"), "x").unwrap();
        std::fs::write(dir.join("secret"), "s").unwrap();
        assert_eq!(read_in(&dir, "sub/f", 10).unwrap(), b"x");
        std::os::unix::fs::symlink(dir.join("secret"), dir.join("sub/link")).unwrap();
        assert!(matches!(read_in(&dir, "sub/link", 10), Err(ReadError::Link)));
        std::os::unix::fs::symlink(dir.join("sub"), dir.join("dirlink")).unwrap();
        assert!(matches!(read_in(&dir, "dirlink/f", 10), Err(ReadError::Link)), "{:?}", read_in(&dir, "dirlink/f", 10));
        assert!(matches!(read_in(&dir, "../x", 10), Err(ReadError::BadPath)));
        assert!(matches!(read_in(&dir, "/etc/passwd", 10), Err(ReadError::BadPath)));
        std::fs::remove_dir_all(dir).unwrap();
    }

    #[test]
    fn a_fifo_is_refused_without_waiting_for_a_writer() {
        let dir = tempdir();
        let fifo = dir.join("fifo");
        let c = std::ffi::CString::new(fifo.as_os_str().as_bytes()).unwrap();
        // SAFETY: a valid path.
        assert_eq!(unsafe { libc::mkfifo(c.as_ptr(), 0o600) }, 0);
        assert!(matches!(read_file(&fifo, 10), Err(ReadError::NotRegular("a FIFO"))));
        assert!(matches!(read_in(&dir, "fifo", 10), Err(ReadError::NotRegular("a FIFO"))));
        std::fs::remove_dir_all(dir).unwrap();
    }

    #[test]
    fn owner_and_link_count_are_checked_when_asked() {
        let dir = tempdir();
        std::fs::write(dir.join("f"), "x").unwrap();
        // SAFETY: no preconditions.
        let me = unsafe { libc::geteuid() };
        let ok = Expect { owner: Some(me), single_link: true, settled: true };
        assert_eq!(read_in_expecting(&dir, Path::new("f"), 10, ok).unwrap(), b"x");
        let other = Expect { owner: Some(me.wrapping_add(1)), ..Expect::default() };
        assert!(matches!(read_in_expecting(&dir, Path::new("f"), 10, other), Err(ReadError::Owner { .. })));
        std::fs::hard_link(dir.join("f"), dir.join("g")).unwrap();
        assert!(matches!(read_in_expecting(&dir, Path::new("g"), 10, ok), Err(ReadError::HardLink(2))));
        std::fs::remove_dir_all(dir).unwrap();
    }

    #[test]
    fn replacing_writes_never_go_through_a_link() {
        let dir = tempdir();
        std::fs::write(dir.join("secret"), "keep").unwrap();
        std::os::unix::fs::symlink(dir.join("secret"), dir.join("out")).unwrap();
        write_replacing(&dir.join("out"), b"new", 0o600).unwrap();
        assert_eq!(std::fs::read_to_string(dir.join("secret")).unwrap(), "keep");
        assert_eq!(std::fs::read_to_string(dir.join("out")).unwrap(), "new");
        use std::os::unix::fs::PermissionsExt;
        assert_eq!(std::fs::metadata(dir.join("out")).unwrap().permissions().mode() & 0o777, 0o600);
        std::os::unix::fs::symlink(dir.join("secret"), dir.join("stream")).unwrap();
        drop(create_replacing(&dir.join("stream"), 0o644).unwrap());
        assert_eq!(std::fs::read_to_string(dir.join("secret")).unwrap(), "keep");
        std::fs::remove_dir_all(dir).unwrap();
    }

    fn tempdir() -> std::path::PathBuf {
        use std::sync::atomic::{AtomicU32, Ordering};
        static N: AtomicU32 = AtomicU32::new(0);
        let n = N.fetch_add(1, Ordering::Relaxed);
        let dir = std::env::temp_dir().join(format!("dycot-interface-files-{}-{n}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        dir
    }
}
