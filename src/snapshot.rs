//! Snapshot files: one run's name and state, written atomically.
//!
//! Layout: a frame (magic `LTRUN\0`, version, CRC-32; see
//! `state.rs`) around the run name's length (`u16`) and UTF-8 bytes, then the
//! engine's exported state (which carries its own version and checksum). A file is written to a temporary
//! name, synced, and renamed over the old one, so a crash leaves either the
//! old snapshot or the new one, never a torn file under the real name.

use std::fs;
use std::io::{self, Write};
use std::path::{Path, PathBuf};

use crate::engine::Engine;
use crate::state::Frame;

/// The snapshot file format this build writes and reads.
pub const SNAPSHOT_VERSION: u16 = 1;
/// The extension of snapshot files.
pub const EXTENSION: &str = "litee";

const SNAPSHOT: Frame = Frame {
    magic: b"LTRUN\0",
    version: SNAPSHOT_VERSION,
    what: "a litee snapshot",
    kind: "snapshot",
};

/// Whether `name` can name a run (and so a file): 1 to 128 ASCII letters,
/// digits, `.`, `_` or `-`, not starting with `.`.
pub fn valid_run_name(name: &str) -> bool {
    (1..=128).contains(&name.len())
        && !name.starts_with('.')
        && name
            .bytes()
            .all(|b| b.is_ascii_alphanumeric() || matches!(b, b'.' | b'_' | b'-'))
}

/// The path of run `name`'s snapshot in `dir`.
pub fn path_of(dir: &Path, name: &str) -> PathBuf {
    dir.join(format!("{name}.{EXTENSION}"))
}

/// Encodes a run's snapshot.
pub fn encode(name: &str, engine: &Engine) -> io::Result<Vec<u8>> {
    let state = engine.export().map_err(io::Error::other)?;
    let mut rest = Vec::with_capacity(2 + name.len() + state.len());
    rest.extend_from_slice(&(name.len() as u16).to_le_bytes());
    rest.extend_from_slice(name.as_bytes());
    rest.extend_from_slice(&state);
    Ok(SNAPSHOT.encode(&rest))
}

/// Decodes a snapshot into its run name and engine, or says what is wrong.
pub fn decode(bytes: &[u8]) -> Result<(String, Engine), String> {
    let rest = SNAPSHOT.decode(bytes)?;
    let name_len = match rest {
        [a, b, ..] => usize::from(u16::from_le_bytes([*a, *b])),
        _ => return Err("truncated run name".into()),
    };
    let name = rest
        .get(2..2 + name_len)
        .and_then(|n| std::str::from_utf8(n).ok())
        .filter(|n| valid_run_name(n))
        .ok_or("invalid run name")?;
    let engine = Engine::import(&rest[2 + name_len..]).map_err(|e| e.to_string())?;
    Ok((name.to_string(), engine))
}

/// Writes run `name`'s snapshot into `dir` atomically: encoded in full
/// first, then a temporary file, synced, renamed over the old snapshot, then
/// the folder synced. Any failure leaves the old snapshot as it was.
pub fn write(dir: &Path, name: &str, engine: &Engine) -> io::Result<PathBuf> {
    let path = path_of(dir, name);
    let temporary = dir.join(format!(".{name}.{EXTENSION}.tmp"));
    let bytes = encode(name, engine)?;
    {
        let mut file = fs::File::create(&temporary)?;
        file.write_all(&bytes)?;
        file.sync_all()?;
    }
    fs::rename(&temporary, &path)?;
    fs::File::open(dir)?.sync_all()?;
    Ok(path)
}

/// What [`restore`] found in a folder.
#[derive(Debug, Default)]
pub struct Restored {
    /// Runs read back, with their names.
    pub runs: Vec<(String, Engine)>,
    /// Files that could not be read, each renamed to `<file>.corrupt`, with
    /// the reason.
    pub set_aside: Vec<(PathBuf, String)>,
}

/// Reads every snapshot in `dir`. A file that cannot be decoded (or whose
/// name does not match the run inside) is renamed aside and reported, never
/// loaded; only a folder that cannot be listed is an error.
pub fn restore(dir: &Path) -> io::Result<Restored> {
    let mut restored = Restored::default();
    let mut paths: Vec<PathBuf> = fs::read_dir(dir)?
        .filter_map(|entry| entry.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|e| e == EXTENSION))
        .collect();
    paths.sort();
    for path in paths {
        let stem = path
            .file_stem()
            .and_then(|s| s.to_str())
            .unwrap_or_default()
            .to_string();
        let outcome = fs::read(&path)
            .map_err(|e| e.to_string())
            .and_then(|bytes| decode(&bytes))
            .and_then(|(name, engine)| {
                if name == stem {
                    Ok((name, engine))
                } else {
                    Err(format!("holds run {name:?}, not {stem:?}"))
                }
            });
        match outcome {
            Ok(run) => restored.runs.push(run),
            Err(reason) => {
                let aside = path.with_extension(format!("{EXTENSION}.corrupt"));
                let reason = match fs::rename(&path, &aside) {
                    Ok(()) => reason,
                    Err(e) => format!("{reason}; could not set it aside: {e}"),
                };
                restored.set_aside.push((aside, reason));
            }
        }
    }
    Ok(restored)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::Config;

    fn scratch(tag: &str) -> PathBuf {
        let dir = std::env::temp_dir().join(format!("litee-snapshot-{tag}-{}", std::process::id()));
        let _ = fs::remove_dir_all(&dir);
        fs::create_dir_all(&dir).unwrap();
        dir
    }

    fn engine_with_rows() -> Engine {
        let mut engine = Engine::new(Config::new(3)).unwrap();
        engine
            .observe(&[1.0, 2.0, 3.0, 0.5, -1.0, 0.0], None)
            .unwrap();
        engine
    }

    #[test]
    fn a_written_snapshot_restores_the_same_run() {
        let dir = scratch("roundtrip");
        let engine = engine_with_rows();
        write(&dir, "job-1", &engine).unwrap();
        let restored = restore(&dir).unwrap();
        assert!(restored.set_aside.is_empty());
        assert_eq!(restored.runs, vec![("job-1".to_string(), engine)]);
        fs::remove_dir_all(dir).unwrap();
    }

    #[test]
    fn damaged_files_are_set_aside_and_the_rest_restored() {
        let dir = scratch("damaged");
        let engine = engine_with_rows();
        write(&dir, "good", &engine).unwrap();
        let torn = write(&dir, "torn", &engine).unwrap();
        let bytes = fs::read(&torn).unwrap();
        fs::write(&torn, &bytes[..bytes.len() / 2]).unwrap();
        fs::write(path_of(&dir, "junk"), b"not a snapshot").unwrap();
        let renamed = path_of(&dir, "renamed");
        fs::copy(path_of(&dir, "good"), &renamed).unwrap();

        let restored = restore(&dir).unwrap();
        assert_eq!(restored.runs.len(), 1);
        assert_eq!(restored.runs[0].0, "good");
        assert_eq!(restored.set_aside.len(), 3);
        for want in [
            "bad magic",
            "holds run \"good\", not \"renamed\"",
            "checksum mismatch",
        ] {
            let found = restored
                .set_aside
                .iter()
                .any(|(_, reason)| reason.contains(want));
            assert!(found, "{want}: {:?}", restored.set_aside);
        }
        assert!(!torn.exists() && torn.with_extension("litee.corrupt").exists());
        // A second start finds only the good run and nothing more to set aside.
        let again = restore(&dir).unwrap();
        assert_eq!((again.runs.len(), again.set_aside.len()), (1, 0));
        fs::remove_dir_all(dir).unwrap();
    }

    #[test]
    fn run_names_are_safe_file_names() {
        for good in ["a", "job-1", "ppo_swimmer.seed3", &"x".repeat(128)] {
            assert!(valid_run_name(good), "{good}");
        }
        for bad in [
            "",
            ".hidden",
            "a/b",
            "../up",
            "sp ace",
            "é",
            &"x".repeat(129),
        ] {
            assert!(!valid_run_name(bad), "{bad}");
        }
    }
}
