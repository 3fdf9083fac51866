//! Reading files that users, LLMs or clients wrote (snippets, descriptors, checkpoints, saved
//! findings) without trusting their size or kind.

use std::io::Read;
use std::path::Path;

/// Reads `path` when it is a regular file (after following symlinks) of at most `cap` bytes.
///
/// A device (`/dev/zero`), a pipe or a FIFO has no length to check first and may never end or
/// never start; they are refused before opening, and the read itself stops after `cap + 1`
/// bytes, so a file that grows or is swapped after the check is bounded too.
pub fn read_limited(path: &Path, cap: u64) -> std::io::Result<Vec<u8>> {
    use std::io::{Error, ErrorKind};
    let meta = std::fs::metadata(path)?;
    if !meta.is_file() {
        let what = if meta.is_dir() { "a directory" } else { "not a regular file" };
        return Err(Error::new(ErrorKind::InvalidInput, what));
    }
    if meta.len() > cap {
        return Err(Error::new(ErrorKind::InvalidData, format!("{} bytes; at most {cap}", meta.len())));
    }
    let mut bytes = Vec::with_capacity(meta.len() as usize);
    std::fs::File::open(path)?.take(cap + 1).read_to_end(&mut bytes)?;
    if bytes.len() as u64 > cap {
        return Err(Error::new(ErrorKind::InvalidData, format!("more than {cap} bytes")));
    }
    Ok(bytes)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_regular_files_within_the_cap_are_read() {
        let dir = std::env::temp_dir().join(format!("dycot-spec-files-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let f = dir.join("a.txt");
        std::fs::write(&f, "hello").unwrap();
        assert_eq!(read_limited(&f, 5).unwrap(), b"hello");
        assert!(read_limited(&f, 4).unwrap_err().to_string().contains("at most 4"));
        assert!(read_limited(&dir, 100).unwrap_err().to_string().contains("directory"));
        assert!(read_limited(Path::new("/dev/zero"), 100).unwrap_err().to_string().contains("not a regular file"));
        std::fs::remove_dir_all(dir).unwrap();
    }
}
