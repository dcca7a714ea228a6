//! Checkpoint files: the complete state of a [`Simulation`], so that a restarted run continues
//! bit-identically to an uninterrupted one (particles, contact history, open binary-collision
//! windows, soft clusters, neighbour list, collision tracker, statistics, samples and the step
//! counter). The thread count is not stored: results do not depend on it.
//!
//! Layout, little endian:
//!
//! | bytes | content |
//! |---|---|
//! | 8 | magic `HDEMCKPT` |
//! | 4 | format version ([`FORMAT_VERSION`]) |
//! | 8 | metadata length m |
//! | 8 | state length s |
//! | 4 | CRC-32 of metadata and state |
//! | m | metadata: the caller's UTF-8 text (the Python layer stores the case and run settings) |
//! | s | state: `postcard` encoding of [`Simulation`] |
//!
//! A file is written to a temporary name in the same folder, flushed to disk and renamed, so a
//! crash mid-write leaves the previous checkpoint intact. A file with another magic, another
//! format version, a wrong length (truncated) or a wrong checksum is refused before anything is
//! decoded.

use std::io::Write;
use std::path::Path;

use crate::error::{Error, Result};
use crate::simulation::Simulation;

/// Version of the checkpoint layout and of the encoded state. Any change to a serialized
/// struct must bump it: files of other versions are refused, never half-read.
pub const FORMAT_VERSION: u32 = 10;
const MAGIC: &[u8; 8] = b"HDEMCKPT";
const HEADER: usize = 8 + 4 + 8 + 8 + 4;

fn io_err(path: &Path, e: impl std::fmt::Display) -> Error {
    Error::Io {
        path: path.display().to_string(),
        message: e.to_string(),
    }
}

fn refuse(path: &Path, message: impl Into<String>) -> Error {
    Error::Checkpoint {
        path: path.display().to_string(),
        message: message.into(),
    }
}

/// The bytes of a checkpoint of `sim` with `metadata`.
pub fn encode(sim: &Simulation, metadata: &str) -> Result<Vec<u8>> {
    let state = postcard::to_stdvec(sim).map_err(|e| Error::Io {
        path: "<checkpoint>".into(),
        message: format!("cannot encode the state: {e}"),
    })?;
    let mut crc = crc32fast::Hasher::new();
    crc.update(metadata.as_bytes());
    crc.update(&state);
    let mut out = Vec::with_capacity(HEADER + metadata.len() + state.len());
    out.extend_from_slice(MAGIC);
    out.extend_from_slice(&FORMAT_VERSION.to_le_bytes());
    out.extend_from_slice(&(metadata.len() as u64).to_le_bytes());
    out.extend_from_slice(&(state.len() as u64).to_le_bytes());
    out.extend_from_slice(&crc.finalize().to_le_bytes());
    out.extend_from_slice(metadata.as_bytes());
    out.extend_from_slice(&state);
    Ok(out)
}

/// Writes a checkpoint of `sim` to `path` atomically (temporary file, fsync, rename).
pub fn save(sim: &Simulation, metadata: &str, path: &Path) -> Result<()> {
    let bytes = encode(sim, metadata)?;
    let dir = match path.parent() {
        Some(d) if !d.as_os_str().is_empty() => d.to_path_buf(),
        _ => std::path::PathBuf::from("."),
    };
    let name = path
        .file_name()
        .ok_or_else(|| io_err(path, "a checkpoint path must name a file"))?;
    let tmp = dir.join(format!(
        ".{}.{}.tmp",
        name.to_string_lossy(),
        std::process::id()
    ));
    let write = || -> std::io::Result<()> {
        std::fs::create_dir_all(&dir)?;
        let mut f = std::fs::File::create(&tmp)?;
        f.write_all(&bytes)?;
        f.sync_all()?;
        drop(f);
        std::fs::rename(&tmp, path)
    };
    write().map_err(|e| {
        let _ = std::fs::remove_file(&tmp);
        io_err(path, e)
    })
}

/// Decodes checkpoint bytes; `path` only names the file in errors. The thread pool is the
/// caller's choice (`threads`, `None` = all cores).
pub fn decode(bytes: &[u8], path: &Path, threads: Option<usize>) -> Result<(Simulation, String)> {
    if bytes.len() < HEADER || &bytes[..8] != MAGIC {
        return Err(refuse(path, "no hybrid-dem checkpoint header"));
    }
    let u32_at = |k: usize| u32::from_le_bytes(bytes[k..k + 4].try_into().expect("4 bytes"));
    let u64_at = |k: usize| u64::from_le_bytes(bytes[k..k + 8].try_into().expect("8 bytes"));
    let version = u32_at(8);
    if version != FORMAT_VERSION {
        return Err(refuse(
            path,
            format!(
                "format version {version}, this hybrid-dem reads version {FORMAT_VERSION} only"
            ),
        ));
    }
    let (m, s) = (u64_at(12), u64_at(20));
    let expected = (HEADER as u64)
        .checked_add(m)
        .and_then(|x| x.checked_add(s));
    if expected != Some(bytes.len() as u64) {
        return Err(refuse(
            path,
            format!(
                "{} bytes where the header announces {} (truncated or damaged)",
                bytes.len(),
                expected.map_or_else(|| "an impossible size".to_string(), |e| e.to_string())
            ),
        ));
    }
    let meta = &bytes[HEADER..HEADER + m as usize];
    let state = &bytes[HEADER + m as usize..];
    let mut crc = crc32fast::Hasher::new();
    crc.update(meta);
    crc.update(state);
    if crc.finalize() != u32_at(28) {
        return Err(refuse(path, "checksum mismatch (damaged file)"));
    }
    let metadata = std::str::from_utf8(meta)
        .map_err(|_| refuse(path, "metadata is not UTF-8"))?
        .to_string();
    let mut sim: Simulation = postcard::from_bytes(state)
        .map_err(|e| refuse(path, format!("cannot decode the state: {e}")))?;
    sim.set_threads(threads)?;
    sim.restore_derived();
    Ok((sim, metadata))
}

/// Reads a checkpoint written by [`save`].
pub fn load(path: &Path, threads: Option<usize>) -> Result<(Simulation, String)> {
    let bytes = std::fs::read(path).map_err(|e| io_err(path, e))?;
    decode(&bytes, path, threads)
}
