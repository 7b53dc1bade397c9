//! Signed CoTs: an HMAC-SHA256 over what a CoT answers and says, under a per-constellation key
//! that only the reasoner (which signs) and the actor (which verifies) hold. The interceptor's hop
//! forwards the tag untouched and cannot make a new one, so any change to the tokens, and any CoT
//! replayed into another step or episode, fails verification.
//!
//! The tag covers a domain label, the episode attempt id, the step, the sender's sequence number,
//! the token count and every token id (little-endian), so it cannot be moved between messages.

use crate::messages::{ActionChunk, ControlRequest, EpisodeRequest, TokenHeader};
use crate::stamp::Stamp;
use hmac::{Hmac, Mac};
use sha2::Sha256;
use std::path::{Path, PathBuf};

/// Nanoseconds since the Unix epoch (CLOCK_REALTIME): the clock signed requests are dated by.
pub fn realtime_ns() -> u64 {
    std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_nanos() as u64)
}

/// Bytes of a key.
pub const KEY_LEN: usize = 32;

/// The domain label of CoT tags (a key used for another kind of message never verifies a CoT).
const COT_DOMAIN: &[u8] = b"cotbus/cot/v1";
/// The domain label of action-chunk tags.
const ACTION_DOMAIN: &[u8] = b"cotbus/action/v1";
/// The domain label of control-request tags.
const CONTROL_DOMAIN: &[u8] = b"cotbus/control/v1";
/// The domain label of episode-request tags.
const EPISODE_DOMAIN: &[u8] = b"cotbus/episode/v1";

/// A constellation's signing key.
#[derive(Clone)]
pub struct SigningKey([u8; KEY_LEN]);

impl std::fmt::Debug for SigningKey {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("SigningKey(..)")
    }
}

/// A key file that cannot be used.
#[derive(Debug, thiserror::Error)]
pub enum KeyError {
    #[error("cannot read the key file {}: {source}", path.display())]
    Read {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("the key file {} holds {len} bytes, not {KEY_LEN}", path.display())]
    Length { path: PathBuf, len: usize },
}

impl SigningKey {
    pub fn from_bytes(bytes: [u8; KEY_LEN]) -> Self {
        Self(bytes)
    }

    /// The key in `path` (exactly [`KEY_LEN`] raw bytes).
    pub fn load(path: &Path) -> Result<Self, KeyError> {
        let bytes = std::fs::read(path).map_err(|source| KeyError::Read { path: path.into(), source })?;
        let key: [u8; KEY_LEN] =
            bytes.as_slice().try_into().map_err(|_| KeyError::Length { path: path.into(), len: bytes.len() })?;
        Ok(Self(key))
    }

    fn cot_mac(&self, episode_id: u64, step: u32, header: &TokenHeader, tokens: &[u32]) -> Hmac<Sha256> {
        let mut mac = Hmac::<Sha256>::new_from_slice(&self.0).expect("HMAC takes a key of any length");
        mac.update(COT_DOMAIN);
        mac.update(&episode_id.to_le_bytes());
        mac.update(&step.to_le_bytes());
        mac.update(&header.sequence.to_le_bytes());
        mac.update(&header.draft.to_le_bytes());
        mac.update(&(tokens.len() as u64).to_le_bytes());
        for t in tokens {
            mac.update(&t.to_le_bytes());
        }
        mac
    }

    /// Signs a CoT: writes the tag over the header's episode, step, sequence and draft and `tokens`.
    pub fn sign_cot(&self, header: &mut TokenHeader, tokens: &[u32]) {
        let tag = self.cot_mac(header.episode_id, header.step, header, tokens).finalize().into_bytes();
        header.mac.copy_from_slice(&tag);
    }

    /// The tag of an action chunk: over every byte of it but the stamp (which each hop marks) and
    /// the tag itself.
    fn chunk_mac(&self, chunk: &ActionChunk) -> Hmac<Sha256> {
        let mut bare = *chunk;
        bare.mac = [0; 32];
        bare.stamp = Stamp::default();
        let mut mac = Hmac::<Sha256>::new_from_slice(&self.0).expect("HMAC takes a key of any length");
        mac.update(ACTION_DOMAIN);
        mac.update(bytemuck::bytes_of(&bare));
        mac
    }

    /// Signs an action chunk (the actor, last thing before it sends).
    pub fn sign_chunk(&self, chunk: &mut ActionChunk) {
        let tag = self.chunk_mac(chunk).finalize().into_bytes();
        chunk.mac.copy_from_slice(&tag);
    }

    /// Whether `chunk` carries this key's tag (the simulator, before it executes a chunk).
    pub fn verify_chunk(&self, chunk: &ActionChunk) -> bool {
        self.chunk_mac(chunk).verify_slice(&chunk.mac).is_ok()
    }

    fn control_mac(&self, req: &ControlRequest) -> Hmac<Sha256> {
        let mut bare = *req;
        bare.mac = [0; 32];
        let mut mac = Hmac::<Sha256>::new_from_slice(&self.0).expect("HMAC takes a key of any length");
        mac.update(CONTROL_DOMAIN);
        mac.update(bytemuck::bytes_of(&bare));
        mac
    }

    /// Signs a control request (a client holding the constellation's control key).
    pub fn sign_control(&self, req: &mut ControlRequest) {
        let tag = self.control_mac(req).finalize().into_bytes();
        req.mac.copy_from_slice(&tag);
    }

    /// Whether `req` carries this key's tag (the interceptor, before it changes a policy).
    pub fn verify_control(&self, req: &ControlRequest) -> bool {
        self.control_mac(req).verify_slice(&req.mac).is_ok()
    }

    fn episode_mac(&self, req: &EpisodeRequest) -> Hmac<Sha256> {
        let mut bare = *req;
        bare.mac = [0; 32];
        let mut mac = Hmac::<Sha256>::new_from_slice(&self.0).expect("HMAC takes a key of any length");
        mac.update(EPISODE_DOMAIN);
        mac.update(bytemuck::bytes_of(&bare));
        mac
    }

    /// Signs an episode request (the supervisor's runner).
    pub fn sign_episode(&self, req: &mut EpisodeRequest) {
        let tag = self.episode_mac(req).finalize().into_bytes();
        req.mac.copy_from_slice(&tag);
    }

    /// Whether `req` carries this key's tag (the simulator, before it plays an episode).
    pub fn verify_episode(&self, req: &EpisodeRequest) -> bool {
        self.episode_mac(req).verify_slice(&req.mac).is_ok()
    }

    /// Whether `header` and `tokens` carry this key's tag for the cycle `(episode_id, step)` the
    /// verifier is answering (not the one the header claims): a CoT signed for another step or
    /// episode fails. The comparison takes constant time.
    pub fn verify_cot(&self, header: &TokenHeader, tokens: &[u32], episode_id: u64, step: u32) -> bool {
        self.cot_mac(episode_id, step, header, tokens).verify_slice(&header.mac).is_ok()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn signed(key: &SigningKey, tokens: &[u32]) -> TokenHeader {
        let mut h = TokenHeader { episode_id: 7, step: 30, sequence: 4, ..TokenHeader::default() };
        key.sign_cot(&mut h, tokens);
        h
    }

    #[test]
    fn a_signed_cot_verifies_and_any_change_does_not() {
        let key = SigningKey::from_bytes([9; KEY_LEN]);
        let tokens = [5, 6, 7, 8];
        let h = signed(&key, &tokens);
        assert!(key.verify_cot(&h, &tokens, 7, 30));
        assert!(!key.verify_cot(&h, &[5, 6, 7, 9], 7, 30), "a changed token");
        assert!(!key.verify_cot(&h, &[5, 6, 7], 7, 30), "a dropped token");
        assert!(!key.verify_cot(&h, &tokens, 7, 40), "replayed into another step");
        assert!(!key.verify_cot(&h, &tokens, 8, 30), "replayed into another attempt");
        assert!(!key.verify_cot(&TokenHeader { sequence: 5, ..h }, &tokens, 7, 30), "another sequence number");
        assert!(!key.verify_cot(&TokenHeader { draft: 1, ..h }, &tokens, 7, 30), "another draft");
        assert!(!SigningKey::from_bytes([1; KEY_LEN]).verify_cot(&h, &tokens, 7, 30), "another key");
        assert!(!key.verify_cot(&TokenHeader { mac: [0; 32], ..h }, &tokens, 7, 30), "no tag");
    }

    #[test]
    fn a_signed_chunk_verifies_whatever_its_stamp_and_any_other_change_does_not() {
        let key = SigningKey::from_bytes([3; KEY_LEN]);
        let mut chunk = ActionChunk { episode_id: 2, step: 50, flags: 6, ..ActionChunk::default() };
        chunk.actions[3][1] = 0.25;
        key.sign_chunk(&mut chunk);
        assert!(key.verify_chunk(&chunk));
        let mut stamped = chunk;
        stamped.stamp.mark_recv(crate::Hop::Action);
        assert!(key.verify_chunk(&stamped), "the receive stamp broke the tag");
        for forge in [
            ActionChunk { step: 60, ..chunk },
            ActionChunk { flags: 0, ..chunk },
            ActionChunk { episode_id: 3, ..chunk },
            ActionChunk { mac: [0; 32], ..chunk },
        ] {
            assert!(!key.verify_chunk(&forge), "{forge:?}");
        }
        let mut moved = chunk;
        moved.actions[0][0] = 1.0;
        assert!(!key.verify_chunk(&moved));
        assert!(!SigningKey::from_bytes([4; KEY_LEN]).verify_chunk(&chunk));
    }

    #[test]
    fn a_key_file_of_the_wrong_length_is_refused_by_name() {
        let path = std::env::temp_dir().join(format!("cotbus-key-{}", std::process::id()));
        std::fs::write(&path, [1u8; 31]).unwrap();
        let e = SigningKey::load(&path).unwrap_err().to_string();
        assert!(e.contains("31 bytes, not 32") && e.contains("cotbus-key-"), "{e}");
        std::fs::write(&path, [1u8; 32]).unwrap();
        assert!(SigningKey::load(&path).is_ok());
        std::fs::remove_file(&path).unwrap();
    }
}
