//! Membership by key: a run's secret key, and the message authentication code every
//! message of the run carries under it.
//!
//! Contract:
//! - Each run has its own 256-bit [`RunKey`], in `RUN/run.key` (mode 0600, 64 hex
//!   digits). It is fresh from the operating system's randomness, or derived from a
//!   base key the user holds (`--key FILE`) and the run's name and salt, so machines
//!   that hold the base key can compute it without it crossing the network.
//! - The threat model: other users of the machine, and processes that can reach the
//!   run's shared memory (or its network) but not its folder. A process that can read
//!   the run folder is trusted.
//! - A message's MAC is keyed BLAKE3 over its bytes ([`RunKey::tag`]); the receiver
//!   checks it ([`RunKey::verify`], in constant time) before it reads anything else, and
//!   what fails is dropped and counted as `unauthenticated`. The transports' codecs
//!   decide which bytes are covered; this module is the one place the key is used.
//! - The key's bytes are never printed: `Debug` shows `RunKey(..)`.

use std::io::Write;
use std::os::unix::fs::{OpenOptionsExt, PermissionsExt};
use std::path::{Path, PathBuf};

/// A MAC: 32 bytes of keyed BLAKE3.
pub type Tag = [u8; 32];

/// The context string of the run-key derivation (BLAKE3 `derive_key`): fixed, unique
/// to this use, so a base key used elsewhere yields unrelated run keys.
const DERIVE_CONTEXT: &str = "coverage-control 2026-12 run key from base key";

/// A run's secret key.
#[derive(Clone, PartialEq, Eq)]
pub struct RunKey([u8; 32]);

impl std::fmt::Debug for RunKey {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("RunKey(..)")
    }
}

/// Why a key could not be made, read or written.
#[derive(Debug, thiserror::Error)]
pub enum KeyError {
    #[error("no randomness from the operating system for a fresh key: {0}")]
    Random(String),
    #[error("{0}: cannot read the key: {1}")]
    Read(PathBuf, std::io::Error),
    #[error("{0}: cannot write the key: {1}")]
    Write(PathBuf, std::io::Error),
    #[error("{0}: not a key file (it must hold 64 hexadecimal digits)")]
    Format(PathBuf),
    #[error(
        "{0}: the key is readable by other users (mode {1:o}); make it private with `chmod 600`"
    )]
    Exposed(PathBuf, u32),
}

impl RunKey {
    /// The key file's name in a run folder.
    pub const FILE: &'static str = "run.key";

    /// A fresh key from the operating system's randomness.
    pub fn fresh() -> Result<RunKey, KeyError> {
        let mut k = [0u8; 32];
        getrandom::fill(&mut k).map_err(|e| KeyError::Random(e.to_string()))?;
        Ok(RunKey(k))
    }

    /// A fresh random salt, for [`RunKey::derive`].
    pub fn fresh_salt() -> Result<u64, KeyError> {
        let mut s = [0u8; 8];
        getrandom::fill(&mut s).map_err(|e| KeyError::Random(e.to_string()))?;
        Ok(u64::from_le_bytes(s))
    }

    /// The key of run `run` (with `salt`, so two runs of one name differ) under the
    /// base key `base`.
    pub fn derive(base: &RunKey, run: &str, salt: u64) -> RunKey {
        let mut h = blake3::Hasher::new_derive_key(DERIVE_CONTEXT);
        h.update(&base.0);
        h.update(&salt.to_le_bytes());
        h.update(&(run.len() as u64).to_le_bytes());
        h.update(run.as_bytes());
        RunKey(*h.finalize().as_bytes())
    }

    /// The MAC of `bytes`.
    pub fn tag(&self, bytes: &[u8]) -> Tag {
        *blake3::keyed_hash(&self.0, bytes).as_bytes()
    }

    /// The MAC of `parts` one after the other (the same as [`RunKey::tag`] of their
    /// concatenation, without copying them together).
    pub fn tag_parts(&self, parts: &[&[u8]]) -> Tag {
        *self.hash_parts(parts).as_bytes()
    }

    /// Whether `tag` is the MAC of `parts` one after the other (in constant time).
    pub fn verify_parts(&self, parts: &[&[u8]], tag: &Tag) -> bool {
        self.hash_parts(parts) == blake3::Hash::from_bytes(*tag)
    }

    fn hash_parts(&self, parts: &[&[u8]]) -> blake3::Hash {
        let mut h = blake3::Hasher::new_keyed(&self.0);
        for p in parts {
            h.update(p);
        }
        h.finalize()
    }

    /// Whether `tag` is the MAC of `bytes` (compared in constant time).
    pub fn verify(&self, bytes: &[u8], tag: &Tag) -> bool {
        blake3::keyed_hash(&self.0, bytes) == blake3::Hash::from_bytes(*tag)
    }

    /// Reads a key file; refuses one that other users can read.
    pub fn load(path: &Path) -> Result<RunKey, KeyError> {
        let read = |e| KeyError::Read(path.to_path_buf(), e);
        let meta = std::fs::metadata(path).map_err(read)?;
        let mode = meta.permissions().mode() & 0o777;
        if mode & 0o077 != 0 {
            return Err(KeyError::Exposed(path.to_path_buf(), mode));
        }
        let text = std::fs::read_to_string(path).map_err(read)?;
        blake3::Hash::from_hex(text.trim())
            .map(|h| RunKey(*h.as_bytes()))
            .map_err(|_| KeyError::Format(path.to_path_buf()))
    }

    /// Writes the key to `path`, readable by its owner only (an existing file there
    /// is replaced, and made private before the key is written).
    pub fn save(&self, path: &Path) -> Result<(), KeyError> {
        let write = |e| KeyError::Write(path.to_path_buf(), e);
        let mut f = std::fs::OpenOptions::new()
            .write(true)
            .create(true)
            .truncate(true)
            .mode(0o600)
            .open(path)
            .map_err(write)?;
        f.set_permissions(std::fs::Permissions::from_mode(0o600))
            .map_err(write)?;
        writeln!(f, "{}", blake3::Hash::from_bytes(self.0).to_hex()).map_err(write)?;
        f.sync_all().map_err(write)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_tag_verifies_only_its_bytes_under_its_key() {
        let k = RunKey::fresh().unwrap();
        let other = RunKey::fresh().unwrap();
        assert_ne!(k, other);
        let t = k.tag(b"step 7: go north");
        assert!(k.verify(b"step 7: go north", &t));
        assert!(!k.verify(b"step 7: go south", &t));
        assert!(!other.verify(b"step 7: go north", &t));
        assert_eq!(k.tag_parts(&[b"step 7: ", b"go north"]), t);
        assert!(k.verify_parts(&[b"step", b" 7: go north"], &t));
        assert!(!k.verify_parts(&[b"step 7: ", b"go south"], &t));
        let mut flipped = t;
        flipped[31] ^= 1;
        assert!(!k.verify(b"step 7: go north", &flipped));
    }

    #[test]
    fn derived_keys_depend_on_base_name_and_salt() {
        let base = RunKey::fresh().unwrap();
        let k = RunKey::derive(&base, "run-a", 1);
        assert_eq!(k, RunKey::derive(&base, "run-a", 1));
        assert_ne!(k, RunKey::derive(&base, "run-b", 1));
        assert_ne!(k, RunKey::derive(&base, "run-a", 2));
        assert_ne!(k, RunKey::derive(&RunKey::fresh().unwrap(), "run-a", 1));
        // The name's length is hashed too: no two (name, salt) pairs share an input.
        assert_ne!(k, base);
    }

    #[test]
    fn key_files_are_private_and_round_trip() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join(RunKey::FILE);
        let k = RunKey::fresh().unwrap();
        k.save(&path).unwrap();
        let mode = std::fs::metadata(&path).unwrap().permissions().mode() & 0o777;
        assert_eq!(mode, 0o600);
        assert_eq!(RunKey::load(&path).unwrap(), k);
        assert_eq!(format!("{k:?}"), "RunKey(..)");

        std::fs::set_permissions(&path, std::fs::Permissions::from_mode(0o644)).unwrap();
        let e = RunKey::load(&path).unwrap_err().to_string();
        assert!(
            e.contains("readable by other users") && e.contains("644"),
            "{e}"
        );

        std::fs::write(&path, "not hex\n").unwrap();
        std::fs::set_permissions(&path, std::fs::Permissions::from_mode(0o600)).unwrap();
        let e = RunKey::load(&path).unwrap_err().to_string();
        assert!(e.contains("64 hexadecimal digits"), "{e}");
        let e = RunKey::load(&dir.path().join("none"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("cannot read the key"), "{e}");
    }
}
