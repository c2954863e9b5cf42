//! What one peer address may have arriving at once, on both protocols together: a
//! number of uploads, and the bytes they reserved. The byte budget bounds what all
//! uploads reserve, and the minimum upload rate how long each may take; neither stops
//! one client from opening uploads that each keep to the rate and hold their
//! reservation and a queue place until the request timeout (the review's 64 uploads at
//! 64 KiB/s filled a scene's queue; a few such clients declaring 16 MiB each held the
//! whole budget). An upload counts from its admission until its image has arrived
//! (a gRPC stream: its count for as long as it sends, its bytes while a message is
//! arriving).
//!
//! Behind a balancer every upload comes from the balancer's address: set the bounds
//! there (nginx's `limit_conn`, with request buffering, which also absorbs slow
//! uploads) and lift them here (`--max-uploads-per-peer 0`, `--max-upload-bytes-per-peer
//! 0`), as deploy/kubernetes does.

use std::collections::HashMap;
use std::net::IpAddr;
use std::sync::{Arc, Mutex};

/// The peer address of the connection a request came on (a request extension).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct PeerAddr(pub IpAddr);

/// The bounds of one peer; 0: unbounded.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PeerLimits {
    /// Uploads arriving at once (`--max-uploads-per-peer`).
    pub uploads: usize,
    /// Bytes of uploads arriving at once (`--max-upload-bytes-per-peer`).
    pub bytes: u64,
}

/// What one peer has arriving.
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq)]
struct Arriving {
    uploads: usize,
    bytes: u64,
}

/// Uploads arriving now, by peer; a peer with none has no entry.
#[derive(Debug)]
pub(crate) struct PeerUploads {
    limits: PeerLimits,
    arriving: Mutex<HashMap<IpAddr, Arriving>>,
}

/// One upload's place, and the bytes it has arriving; given back when dropped.
#[derive(Debug)]
pub(crate) struct UploadPlace {
    uploads: Arc<PeerUploads>,
    peer: IpAddr,
    bytes: u64,
}

/// Why a peer's upload (or its next bytes) was refused.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum PeerRefusal {
    Uploads(usize),
    Bytes(u64),
}

impl PeerUploads {
    pub(crate) fn new(limits: PeerLimits) -> Arc<PeerUploads> {
        Arc::new(PeerUploads { limits, arriving: Mutex::default() })
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, HashMap<IpAddr, Arriving>> {
        self.arriving.lock().expect("never poisoned: no panics under it")
    }

    /// A place for one more upload of `peer`, or why not. IPv4 peers on an IPv6
    /// socket count as their IPv4 address.
    pub(crate) fn try_start(self: &Arc<Self>, peer: IpAddr) -> Result<UploadPlace, PeerRefusal> {
        let peer = peer.to_canonical();
        let mut arriving = self.lock();
        let now = arriving.entry(peer).or_default();
        if self.limits.uploads > 0 && now.uploads >= self.limits.uploads {
            return Err(PeerRefusal::Uploads(self.limits.uploads));
        }
        now.uploads += 1;
        Ok(UploadPlace { uploads: self.clone(), peer, bytes: 0 })
    }
}

impl UploadPlace {
    /// This upload has `bytes` reserved and arriving now (an HTTP body's declared
    /// size; a gRPC message's, 0 between messages), within the peer's byte bound.
    pub(crate) fn set_arriving(&mut self, bytes: u64) -> Result<(), PeerRefusal> {
        let limit = self.uploads.limits.bytes;
        let mut arriving = self.uploads.lock();
        let now = arriving.get_mut(&self.peer).expect("an entry while a place of it lives");
        let others = now.bytes - self.bytes;
        if limit > 0 && bytes > self.bytes && others + bytes > limit {
            return Err(PeerRefusal::Bytes(limit));
        }
        now.bytes = others + bytes;
        self.bytes = bytes;
        Ok(())
    }
}

impl Drop for UploadPlace {
    fn drop(&mut self) {
        let mut arriving = self.uploads.lock();
        if let Some(now) = arriving.get_mut(&self.peer) {
            now.uploads -= 1;
            now.bytes -= self.bytes;
            if now.uploads == 0 {
                arriving.remove(&self.peer);
            }
        }
    }
}

impl From<PeerRefusal> for effloc_service::ServiceError {
    fn from(refusal: PeerRefusal) -> Self {
        use effloc_service::PeerShare;
        effloc_service::ServiceError::TooManyUploads(match refusal {
            PeerRefusal::Uploads(n) => PeerShare::Uploads(n),
            PeerRefusal::Bytes(n) => PeerShare::Bytes(n),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const A: &str = "10.0.0.1";
    const B: &str = "10.0.0.2";

    fn ip(s: &str) -> IpAddr {
        s.parse().unwrap()
    }

    #[test]
    fn a_peer_gets_its_places_and_no_more_and_others_are_not_affected() {
        let uploads = PeerUploads::new(PeerLimits { uploads: 2, bytes: 0 });
        let first = uploads.try_start(ip(A)).unwrap();
        let _second = uploads.try_start(ip(A)).unwrap();
        assert_eq!(uploads.try_start(ip(A)).unwrap_err(), PeerRefusal::Uploads(2));
        assert!(uploads.try_start(ip(B)).is_ok(), "another peer has its own places");
        drop(first);
        assert!(uploads.try_start(ip(A)).is_ok(), "a place given back is taken again");
    }

    #[test]
    fn a_peer_s_arriving_bytes_are_bounded_together_and_given_back() {
        let uploads = PeerUploads::new(PeerLimits { uploads: 0, bytes: 100 });
        let mut first = uploads.try_start(ip(A)).unwrap();
        let mut second = uploads.try_start(ip(A)).unwrap();
        first.set_arriving(60).unwrap();
        assert_eq!(second.set_arriving(50), Err(PeerRefusal::Bytes(100)));
        second.set_arriving(40).unwrap();
        // Another peer's bytes are its own.
        uploads.try_start(ip(B)).unwrap().set_arriving(100).unwrap();
        // A message that has arrived gives its bytes back; a smaller one always fits.
        first.set_arriving(0).unwrap();
        second.set_arriving(100).unwrap();
        assert_eq!(first.set_arriving(1), Err(PeerRefusal::Bytes(100)));
        drop(second);
        first.set_arriving(100).unwrap();
        drop(first);
        assert!(uploads.lock().is_empty(), "a peer with nothing arriving leaves no entry");
    }

    #[test]
    fn ipv4_mapped_peers_count_as_their_ipv4_address_and_zero_is_unbounded() {
        let uploads = PeerUploads::new(PeerLimits { uploads: 1, bytes: 0 });
        let _v4 = uploads.try_start(ip("10.1.2.3")).unwrap();
        assert!(uploads.try_start(ip("::ffff:10.1.2.3")).is_err());
        let unbounded = PeerUploads::new(PeerLimits { uploads: 0, bytes: 0 });
        let mut places: Vec<_> = (0..1000).map(|_| unbounded.try_start(ip(A)).unwrap()).collect();
        assert!(places.iter_mut().all(|p| p.set_arriving(u64::MAX / 2000).is_ok()));
    }
}
