//! Export and import of a run's whole state as versioned, checksummed bytes.
//!
//! Layout: the magic `LITEE\0`, a little-endian `u16` format version, a
//! little-endian `u32` CRC-32 of the payload, then the payload: the
//! [`Engine`] in MessagePack. Every `f64` travels as its exact bits, so an
//! imported run continues bit-identically.

use crate::engine::{Engine, Matrices};
use crate::error::{Error, Result};

const MAGIC: &[u8; 6] = b"LITEE\0";
/// The format version this build writes and reads.
pub const STATE_VERSION: u16 = 1;
const HEADER: usize = MAGIC.len() + 2 + 4;

impl Engine {
    /// The run's whole state as bytes that [`Engine::import`] restores.
    pub fn export(&self) -> Vec<u8> {
        // Serialising plain data into a Vec cannot fail.
        let payload = rmp_serde::to_vec(self).unwrap_or_default();
        let mut bytes = Vec::with_capacity(HEADER + payload.len());
        bytes.extend_from_slice(MAGIC);
        bytes.extend_from_slice(&STATE_VERSION.to_le_bytes());
        bytes.extend_from_slice(&crc32fast::hash(&payload).to_le_bytes());
        bytes.extend_from_slice(&payload);
        bytes
    }

    /// Restores a run from [`Engine::export`]'s bytes, checking the magic,
    /// version, checksum and the consistency of every part.
    pub fn import(bytes: &[u8]) -> Result<Engine> {
        if bytes.len() < HEADER || &bytes[..MAGIC.len()] != MAGIC {
            return Err(Error::InvalidState("not litee state (bad magic)".into()));
        }
        let version = u16::from_le_bytes([bytes[6], bytes[7]]);
        if version != STATE_VERSION {
            return Err(Error::InvalidState(format!(
                "state format version {version}, this build reads {STATE_VERSION}"
            )));
        }
        let crc = u32::from_le_bytes([bytes[8], bytes[9], bytes[10], bytes[11]]);
        let payload = &bytes[HEADER..];
        if crc32fast::hash(payload) != crc {
            return Err(Error::InvalidState(
                "checksum mismatch (truncated or corrupt)".into(),
            ));
        }
        let engine: Engine = rmp_serde::from_slice(payload)
            .map_err(|e| Error::InvalidState(format!("undecodable payload: {e}")))?;
        engine.check()?;
        Ok(engine)
    }

    fn check(&self) -> Result<()> {
        self.config
            .validate()
            .map_err(|e| Error::InvalidState(e.to_string()))?;
        let dim = self.config.dim;
        match (&self.matrices, self.config.scope) {
            (Matrices::Run(cov), crate::Scope::Run) => cov.check(dim)?,
            (Matrices::Episode(envs), crate::Scope::Episode) => {
                for cov in envs.values() {
                    cov.check(dim)?;
                }
            }
            _ => {
                return Err(Error::InvalidState(
                    "matrices do not match the scope".into(),
                ))
            }
        }
        if !self.moments.is_valid() {
            return Err(Error::InvalidState("running moments out of range".into()));
        }
        Ok(())
    }
}
