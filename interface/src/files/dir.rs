//! A directory held open by descriptor, so that what is written below it stays below it even
//! when someone swaps one of its subdirectories for a link between a check and the write.

use std::fs::File;
use std::io::{Error, ErrorKind, Write};
use std::os::fd::{AsRawFd, FromRawFd, OwnedFd};
use std::os::unix::ffi::OsStrExt;
use std::path::{Component, Path, PathBuf};

use super::{open_at, open_dir, read_opened, Expect, ReadError};

/// Most names [`Dir::names`] returns.
pub const MAX_NAMES: usize = 1 << 20;

/// An open directory. Every path given to its methods is relative to it and walked one
/// component at a time with no symbolic link followed, so a planted link can neither lead a
/// read out of the directory nor a write through it.
#[derive(Debug)]
pub struct Dir {
    fd: OwnedFd,
    path: PathBuf,
}

impl Dir {
    /// Opens `path`, which may be reached through links (the caller chose it).
    pub fn open(path: &Path) -> Result<Dir, ReadError> {
        let fd = open_dir(libc::AT_FDCWD, path.as_os_str().as_bytes(), true)?;
        Ok(Dir { fd, path: path.to_path_buf() })
    }

    /// Creates `path` (and its parents) when missing, then opens it.
    pub fn create(path: &Path) -> std::io::Result<Dir> {
        std::fs::create_dir_all(path)?;
        Dir::open(path).map_err(into_io)
    }

    /// The path this directory was opened by (for messages).
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// A path that names this directory as it was opened (`/proc/self/fd/N`), whatever has
    /// happened to its name since: for code that takes a path, so that a name swapped for a
    /// link after the open does not redirect it. Valid while this handle lives.
    pub fn held_path(&self) -> PathBuf {
        Path::new("/proc/self/fd").join(self.fd.as_raw_fd().to_string())
    }

    /// The subdirectory `name` (one component), created when missing with permissions `mode`
    /// less the umask; a link or a file standing at that name is an error.
    pub fn sub(&self, name: &str, mode: u32) -> Result<Dir, ReadError> {
        let c = one_name(Path::new(name))?;
        // SAFETY: a valid C string and a directory descriptor this handle owns.
        if unsafe { libc::mkdirat(self.fd.as_raw_fd(), c.as_ptr(), mode as libc::mode_t) } < 0 {
            let e = Error::last_os_error();
            if e.raw_os_error() != Some(libc::EEXIST) {
                return Err(ReadError::Io(e));
            }
        }
        let fd = open_dir(self.fd.as_raw_fd(), c.as_bytes(), false)?;
        Ok(Dir { fd, path: self.path.join(name) })
    }

    /// Opens `rel` for reading without blocking on a FIFO; the caller checks what it opened
    /// (see [`read_opened`](super::read_opened)).
    pub fn open_file(&self, rel: &Path) -> Result<File, ReadError> {
        let (at, last) = self.walk(rel)?;
        open_at(at.as_ref().unwrap_or(&self.fd).as_raw_fd(), last.as_bytes(), false).map(File::from)
    }

    /// Reads `rel` when it is a regular file of at most `cap` bytes that meets `expect`.
    pub fn read(&self, rel: &Path, cap: u64, expect: Expect) -> Result<Vec<u8>, ReadError> {
        read_opened(self.open_file(rel)?, cap, expect)
    }

    /// Writes `bytes` to a new file beside `rel` and renames it into place: whatever stood at
    /// that name (a planted link) is replaced, never written through, and a reader never sees
    /// half a file.
    pub fn write_replacing(&self, rel: &Path, bytes: &[u8], mode: u32) -> std::io::Result<()> {
        self.write(rel, bytes, mode, false)
    }

    /// [`Dir::write_replacing`] that also syncs the file before the rename and the directory
    /// after it, so a crash leaves either the old file or the whole new one on disk.
    pub fn write_durable(&self, rel: &Path, bytes: &[u8], mode: u32) -> std::io::Result<()> {
        self.write(rel, bytes, mode, true)
    }

    fn write(&self, rel: &Path, bytes: &[u8], mode: u32, durable: bool) -> std::io::Result<()> {
        let (at, last) = self.walk(rel).map_err(into_io)?;
        let at = at.as_ref().unwrap_or(&self.fd).as_raw_fd();
        let tmp = c_string(format!(".{}.{}.tmp", last.to_string_lossy(), std::process::id()).into_bytes())?;
        // SAFETY: a valid C string and a directory descriptor alive for the call; a stale
        // temporary of a crashed writer is removed, whatever it is.
        unsafe { libc::unlinkat(at, tmp.as_ptr(), 0) };
        let flags = libc::O_WRONLY | libc::O_CREAT | libc::O_EXCL | libc::O_NOFOLLOW | libc::O_CLOEXEC;
        // SAFETY: as above.
        let fd = unsafe { libc::openat(at, tmp.as_ptr(), flags, mode as libc::c_uint) };
        if fd < 0 {
            return Err(Error::last_os_error());
        }
        // SAFETY: `fd` was just opened and is owned by nobody else.
        let mut f = File::from(unsafe { OwnedFd::from_raw_fd(fd) });
        let written = f.write_all(bytes).and_then(|_| if durable { f.sync_all() } else { f.flush() });
        drop(f);
        let renamed = written.and_then(|_| {
            // SAFETY: valid C strings and a directory descriptor alive for the call.
            if unsafe { libc::renameat(at, tmp.as_ptr(), at, last.as_ptr()) } < 0 {
                Err(Error::last_os_error())
            } else {
                Ok(())
            }
        });
        if renamed.is_err() {
            // SAFETY: as above.
            unsafe { libc::unlinkat(at, tmp.as_ptr(), 0) };
        } else if durable {
            // SAFETY: `at` is a directory descriptor alive for the call.
            unsafe { libc::fsync(at) };
        }
        renamed
    }

    /// Whether `rel` is a regular file (a link there is not).
    pub fn is_file(&self, rel: &Path) -> bool {
        let Ok((at, last)) = self.walk(rel) else { return false };
        // SAFETY: an all-zero `stat` is a valid value for the call to fill.
        let mut st: libc::stat = unsafe { std::mem::zeroed() };
        let at = at.as_ref().unwrap_or(&self.fd).as_raw_fd();
        // SAFETY: a valid C string, a directory descriptor alive for the call and a `stat` to fill.
        let r = unsafe { libc::fstatat(at, last.as_ptr(), &mut st, libc::AT_SYMLINK_NOFOLLOW) };
        r == 0 && (st.st_mode & libc::S_IFMT) == libc::S_IFREG
    }

    /// The names in this directory (not `.` and `..`; names that are not UTF-8 left out), at
    /// most `MAX_NAMES` of them.
    pub fn names(&self) -> Vec<String> {
        // The listing goes through this handle's descriptor, not the path it was opened by.
        let Ok(rd) = std::fs::read_dir(self.held_path()) else {
            return Vec::new();
        };
        rd.flatten().filter_map(|e| e.file_name().into_string().ok()).take(MAX_NAMES).collect()
    }

    /// Opens `rel` for appending, creating it with permissions `mode` less the umask; a link
    /// or anything but a regular file at that name is refused.
    pub fn open_append(&self, rel: &Path, mode: u32) -> std::io::Result<File> {
        let (at, last) = self.walk(rel).map_err(into_io)?;
        let at = at.as_ref().unwrap_or(&self.fd).as_raw_fd();
        let flags = libc::O_WRONLY
            | libc::O_APPEND
            | libc::O_CREAT
            | libc::O_NOFOLLOW
            | libc::O_NONBLOCK
            | libc::O_NOCTTY
            | libc::O_CLOEXEC;
        // SAFETY: a valid C string and a directory descriptor alive for the call.
        let fd = unsafe { libc::openat(at, last.as_ptr(), flags, mode as libc::c_uint) };
        if fd < 0 {
            let e = Error::last_os_error();
            return Err(match e.raw_os_error() {
                Some(libc::ELOOP) => {
                    Error::new(ErrorKind::InvalidInput, "a symbolic link, which is not written through")
                }
                _ => e,
            });
        }
        // SAFETY: `fd` was just opened and is owned by nobody else.
        let f = File::from(unsafe { OwnedFd::from_raw_fd(fd) });
        if !f.metadata()?.is_file() {
            return Err(Error::new(ErrorKind::InvalidInput, "not a regular file"));
        }
        Ok(f)
    }

    /// Removes the file (not a directory) `rel`; a missing file is not an error.
    pub fn remove(&self, rel: &Path) -> std::io::Result<()> {
        let (at, last) = self.walk(rel).map_err(into_io)?;
        // SAFETY: a valid C string and a directory descriptor alive for the call.
        if unsafe { libc::unlinkat(at.as_ref().unwrap_or(&self.fd).as_raw_fd(), last.as_ptr(), 0) } < 0 {
            let e = Error::last_os_error();
            if e.raw_os_error() != Some(libc::ENOENT) {
                return Err(e);
            }
        }
        Ok(())
    }

    /// Opens the directories of `rel` but its last component, none followed through a link;
    /// `None` when `rel` names a file of this directory itself.
    fn walk(&self, rel: &Path) -> Result<(Option<OwnedFd>, std::ffi::CString), ReadError> {
        let mut parts = Vec::new();
        for c in rel.components() {
            match c {
                Component::Normal(p) => parts.push(p.as_bytes()),
                Component::CurDir => {}
                _ => return Err(ReadError::BadPath),
            }
        }
        let Some((last, dirs)) = parts.split_last() else { return Err(ReadError::BadPath) };
        let mut at: Option<OwnedFd> = None;
        for d in dirs {
            let fd = open_dir(at.as_ref().unwrap_or(&self.fd).as_raw_fd(), d, false)?;
            at = Some(fd);
        }
        Ok((at, std::ffi::CString::new(*last).map_err(|_| ReadError::BadPath)?))
    }
}

fn one_name(name: &Path) -> Result<std::ffi::CString, ReadError> {
    let mut c = name.components();
    match (c.next(), c.next()) {
        (Some(Component::Normal(n)), None) => std::ffi::CString::new(n.as_bytes()).map_err(|_| ReadError::BadPath),
        _ => Err(ReadError::BadPath),
    }
}

fn c_string(bytes: Vec<u8>) -> std::io::Result<std::ffi::CString> {
    std::ffi::CString::new(bytes).map_err(|_| Error::new(ErrorKind::InvalidInput, "a name with a NUL byte"))
}

fn into_io(e: ReadError) -> Error {
    match e {
        ReadError::Io(e) => e,
        ReadError::NotFound => Error::new(ErrorKind::NotFound, "no such file or directory"),
        other => Error::new(ErrorKind::InvalidInput, other.to_string()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_swapped_subdirectory_does_not_lead_writes_out() {
        let t = tempfile::tempdir().unwrap();
        let outside = t.path().join("outside");
        std::fs::create_dir(&outside).unwrap();
        let root = Dir::create(&t.path().join("run")).unwrap();
        let iter = root.sub("iter-01", 0o755).unwrap();
        // The subdirectory is swapped for a link after it was opened: writes through the
        // handle still land in the directory that was opened (now unlinked), never outside.
        std::fs::rename(t.path().join("run/iter-01"), t.path().join("run/moved")).unwrap();
        std::os::unix::fs::symlink(&outside, t.path().join("run/iter-01")).unwrap();
        iter.write_replacing(Path::new("a.json"), b"{}", 0o644).unwrap();
        assert!(t.path().join("run/moved/a.json").is_file());
        assert!(!outside.join("a.json").exists());
        // Paths through the link are refused, and so is opening it as a subdirectory.
        assert!(root.write_replacing(Path::new("iter-01/b.json"), b"{}", 0o644).is_err());
        assert!(matches!(root.sub("iter-01", 0o755), Err(ReadError::Link)));
        assert!(matches!(root.read(Path::new("iter-01/a.json"), 10, Expect::default()), Err(ReadError::Link)));
        assert!(std::fs::read_dir(&outside).unwrap().next().is_none());
    }

    #[test]
    fn planted_links_are_replaced_or_refused() {
        let t = tempfile::tempdir().unwrap();
        let secret = t.path().join("secret");
        std::fs::write(&secret, "keep").unwrap();
        let root = Dir::create(&t.path().join("run")).unwrap();
        std::os::unix::fs::symlink(&secret, t.path().join("run/state.json")).unwrap();
        root.write_replacing(Path::new("state.json"), b"new", 0o644).unwrap();
        assert_eq!(std::fs::read_to_string(&secret).unwrap(), "keep");
        assert_eq!(root.read(Path::new("state.json"), 10, Expect::default()).unwrap(), b"new");
        std::os::unix::fs::symlink(&secret, t.path().join("run/events.jsonl")).unwrap();
        assert!(root.open_append(Path::new("events.jsonl"), 0o644).unwrap_err().to_string().contains("symbolic link"));
        root.remove(Path::new("events.jsonl")).unwrap();
        assert!(secret.exists());
        assert!(root.open_append(Path::new("events.jsonl"), 0o644).is_ok());
        assert!(root.is_file(Path::new("events.jsonl")) && !root.is_file(Path::new("nope")));
        root.write_durable(Path::new("d.json"), b"1", 0o600).unwrap();
        let mut names = root.names();
        names.sort();
        assert_eq!(names, ["d.json", "events.jsonl", "state.json"]);
        for bad in ["../x", "/etc/passwd", ""] {
            assert!(root.write_replacing(Path::new(bad), b"x", 0o644).is_err(), "{bad}");
        }
        assert!(matches!(root.sub("a/b", 0o755), Err(ReadError::BadPath)));
    }
}
