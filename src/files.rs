//! Ground-level file helpers shared by every floor: atomic replacement of a file, JSON files and
//! the sha256 of a file. Every error names the path it happened at.

use serde::Serialize;
use sha2::{Digest, Sha256};
use std::io::Read;
use std::path::{Path, PathBuf};

/// An I/O error at a path.
#[derive(Debug, thiserror::Error)]
#[error("{}: {source}", path.display())]
pub struct FileError {
    pub path: PathBuf,
    #[source]
    pub source: std::io::Error,
}

impl FileError {
    pub fn new(path: &Path, source: std::io::Error) -> Self {
        Self {
            path: path.to_path_buf(),
            source,
        }
    }
}

/// The temporary sibling `path` is written to before the rename: `path` with `.tmp` appended.
pub fn tmp_path(path: &Path) -> PathBuf {
    let mut tmp = path.as_os_str().to_owned();
    tmp.push(".tmp");
    PathBuf::from(tmp)
}

/// Replace `path` atomically: `write` fills the temporary sibling ([`tmp_path`]), which is then
/// renamed over `path`, so a reader never sees a half-written file.
pub fn replace_with<E, F>(path: &Path, write: F) -> Result<(), E>
where
    E: From<FileError>,
    F: FnOnce(&Path) -> Result<(), E>,
{
    let tmp = tmp_path(path);
    write(&tmp)?;
    std::fs::rename(&tmp, path).map_err(|e| E::from(FileError::new(path, e)))
}

/// Write `bytes` to `path` atomically.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), FileError> {
    replace_with::<FileError, _>(path, |tmp| {
        std::fs::write(tmp, bytes).map_err(|e| FileError::new(tmp, e))
    })
}

/// Write `value` as pretty-printed JSON to `path` atomically.
pub fn write_json<T: Serialize + ?Sized>(path: &Path, value: &T) -> Result<(), FileError> {
    let text = serde_json::to_string_pretty(value).map_err(|e| FileError::new(path, e.into()))?;
    write_atomic(path, text.as_bytes())
}

/// Lowercase hex sha256 of a byte slice.
pub fn sha256_hex(bytes: &[u8]) -> String {
    hex::encode(Sha256::digest(bytes))
}

/// Lowercase hex sha256 of a file, streamed, and the file's length in bytes.
pub fn sha256_file(path: &Path) -> Result<(String, u64), FileError> {
    let io = |e| FileError::new(path, e);
    let mut f = std::fs::File::open(path).map_err(io)?;
    let mut h = Sha256::new();
    let mut buf = vec![0u8; 1 << 20];
    let mut total = 0u64;
    loop {
        let n = f.read(&mut buf).map_err(io)?;
        if n == 0 {
            break;
        }
        total += n as u64;
        h.update(&buf[..n]);
    }
    Ok((hex::encode(h.finalize()), total))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn atomic_writes_replace_and_leave_no_temporary() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("a.json");
        write_atomic(&path, b"old").unwrap();
        write_json(&path, &serde_json::json!({"k": 1})).unwrap();
        assert_eq!(std::fs::read_to_string(&path).unwrap(), "{\n  \"k\": 1\n}");
        assert!(!tmp_path(&path).exists());
        let (hex, len) = sha256_file(&path).unwrap();
        assert_eq!(len, 12);
        assert_eq!(hex, hex::encode(Sha256::digest(b"{\n  \"k\": 1\n}")));
        let err = sha256_file(&dir.path().join("missing")).unwrap_err();
        assert!(err.to_string().contains("missing"), "{err}");
    }
}
