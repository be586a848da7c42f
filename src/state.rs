//! Export and import of a run's whole state as versioned, checksummed bytes.
//!
//! Layout: a [`Frame`] with the magic `LITEE\0` around the [`Engine`] in
//! MessagePack. Every `f64` travels as its exact bits, so an
//! imported run continues bit-identically.

use crate::engine::{Engine, Matrices};
use crate::error::{Error, Result};

/// The format version this build writes and reads.
pub const STATE_VERSION: u16 = 1;

const STATE: Frame = Frame {
    magic: b"LITEE\0",
    version: STATE_VERSION,
    what: "litee state",
    kind: "state",
};

/// A versioned, checksummed byte frame: a 6-byte magic, a little-endian
/// `u16` format version, a little-endian `u32` CRC-32 of the payload, then
/// the payload. State bytes and snapshot files are both framed this way.
pub(crate) struct Frame {
    /// The magic that opens the frame.
    pub magic: &'static [u8; 6],
    /// The format version this build writes and reads.
    pub version: u16,
    /// What the frame holds, for "not ..." errors ("litee state").
    pub what: &'static str,
    /// The format's short name, for version errors ("state").
    pub kind: &'static str,
}

impl Frame {
    const HEADER: usize = 6 + 2 + 4;

    /// `payload` in a frame.
    pub fn encode(&self, payload: &[u8]) -> Vec<u8> {
        let mut bytes = Vec::with_capacity(Self::HEADER + payload.len());
        bytes.extend_from_slice(self.magic);
        bytes.extend_from_slice(&self.version.to_le_bytes());
        bytes.extend_from_slice(&crc32fast::hash(payload).to_le_bytes());
        bytes.extend_from_slice(payload);
        bytes
    }

    /// The payload of a frame, after checking its magic, version and checksum.
    pub fn decode<'a>(&self, bytes: &'a [u8]) -> std::result::Result<&'a [u8], String> {
        if bytes.len() < Self::HEADER || &bytes[..6] != self.magic {
            return Err(format!("not {} (bad magic)", self.what));
        }
        let version = u16::from_le_bytes([bytes[6], bytes[7]]);
        if version != self.version {
            return Err(format!(
                "{} format version {version}, this build reads {}",
                self.kind, self.version
            ));
        }
        let crc = u32::from_le_bytes([bytes[8], bytes[9], bytes[10], bytes[11]]);
        let payload = &bytes[Self::HEADER..];
        if crc32fast::hash(payload) != crc {
            return Err("checksum mismatch (truncated or corrupt)".into());
        }
        Ok(payload)
    }
}

impl Engine {
    /// The run's whole state as bytes that [`Engine::import`] restores.
    /// Fails, never with short bytes, if the state cannot be serialised.
    pub fn export(&self) -> Result<Vec<u8>> {
        let payload = rmp_serde::to_vec(self).map_err(|e| Error::Encode(e.to_string()))?;
        Ok(STATE.encode(&payload))
    }

    /// Restores a run from [`Engine::export`]'s bytes, checking the magic,
    /// version, checksum and the consistency of every part.
    pub fn import(bytes: &[u8]) -> Result<Engine> {
        let payload = STATE.decode(bytes).map_err(Error::InvalidState)?;
        let mut engine: Engine = rmp_serde::from_slice(payload)
            .map_err(|e| Error::InvalidState(format!("undecodable payload: {e}")))?;
        engine.restore()?;
        Ok(engine)
    }

    /// Checks every part of a decoded state and sets what is derived.
    fn restore(&mut self) -> Result<()> {
        self.config
            .validate()
            .map_err(|e| Error::InvalidState(e.to_string()))?;
        let (dim, ridge) = (self.config.dim, self.config.ridge);
        match (&mut self.matrices, self.config.scope) {
            (Matrices::Run(cov), crate::Scope::Run) => cov.restore(dim, ridge)?,
            (Matrices::Episode(envs), crate::Scope::Episode) => {
                for cov in envs.values_mut() {
                    cov.restore(dim, ridge)?;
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
