//! How many uploads one peer address may have arriving at once, on both protocols
//! together. The byte budget bounds what all uploads reserve, and the minimum upload
//! rate how long each may take; neither stops one client from opening dozens of
//! uploads that each keep to the rate and hold their reservation and a queue place
//! until the request timeout (the review's 64 uploads at 64 KiB/s filled a scene's
//! queue). An upload counts from its admission until its image has arrived whole;
//! a gRPC stream counts as one for as long as it sends.
//!
//! Behind a balancer every upload comes from the balancer's address: set the bound
//! there (nginx's `limit_conn`, with request buffering, which also absorbs slow
//! uploads) and lift it here (`--max-uploads-per-peer 0`), as deploy/kubernetes does.

use std::collections::HashMap;
use std::net::IpAddr;
use std::sync::{Arc, Mutex};

/// The peer address of the connection a request came on (a request extension).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct PeerAddr(pub IpAddr);

/// Uploads arriving now, by peer; a peer with none has no entry.
#[derive(Debug)]
pub(crate) struct PeerUploads {
    /// 0: unbounded.
    max: usize,
    arriving: Mutex<HashMap<IpAddr, usize>>,
}

/// One upload's place, given back when dropped.
#[derive(Debug)]
pub(crate) struct UploadPlace {
    uploads: Arc<PeerUploads>,
    peer: IpAddr,
}

impl PeerUploads {
    pub(crate) fn new(max: usize) -> Arc<PeerUploads> {
        Arc::new(PeerUploads { max, arriving: Mutex::default() })
    }

    pub(crate) fn max(&self) -> usize {
        self.max
    }

    /// A place for one more upload of `peer`, or `None` when it has `max` arriving.
    /// IPv4 peers on an IPv6 socket count as their IPv4 address.
    pub(crate) fn try_start(self: &Arc<Self>, peer: IpAddr) -> Option<UploadPlace> {
        let peer = peer.to_canonical();
        let mut arriving = self.arriving.lock().expect("never poisoned: no panics under it");
        let count = arriving.entry(peer).or_insert(0);
        if self.max > 0 && *count >= self.max {
            if *count == 0 {
                arriving.remove(&peer);
            }
            return None;
        }
        *count += 1;
        Some(UploadPlace { uploads: self.clone(), peer })
    }

    #[cfg(test)]
    fn arriving(&self, peer: IpAddr) -> usize {
        self.arriving.lock().unwrap().get(&peer).copied().unwrap_or(0)
    }

    #[cfg(test)]
    fn peers(&self) -> usize {
        self.arriving.lock().unwrap().len()
    }
}

impl Drop for UploadPlace {
    fn drop(&mut self) {
        let mut arriving = self.uploads.arriving.lock().expect("never poisoned: no panics under it");
        if let Some(count) = arriving.get_mut(&self.peer) {
            *count -= 1;
            if *count == 0 {
                arriving.remove(&self.peer);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_peer_gets_its_places_and_no_more_and_others_are_not_affected() {
        let uploads = PeerUploads::new(2);
        let (a, b): (IpAddr, IpAddr) = ("10.0.0.1".parse().unwrap(), "10.0.0.2".parse().unwrap());
        let first = uploads.try_start(a).unwrap();
        let _second = uploads.try_start(a).unwrap();
        assert!(uploads.try_start(a).is_none());
        assert!(uploads.try_start(b).is_some(), "another peer has its own places");
        drop(first);
        assert!(uploads.try_start(a).is_some(), "a place given back is taken again");
    }

    #[test]
    fn a_peer_with_nothing_arriving_leaves_no_entry() {
        let uploads = PeerUploads::new(1);
        let a: IpAddr = "192.168.1.9".parse().unwrap();
        let place = uploads.try_start(a).unwrap();
        assert_eq!(uploads.arriving(a), 1);
        drop(place);
        assert_eq!(uploads.peers(), 0);
    }

    #[test]
    fn ipv4_mapped_peers_count_as_their_ipv4_address_and_zero_is_unbounded() {
        let uploads = PeerUploads::new(1);
        let _v4 = uploads.try_start("10.1.2.3".parse().unwrap()).unwrap();
        assert!(uploads.try_start("::ffff:10.1.2.3".parse().unwrap()).is_none());
        let unbounded = PeerUploads::new(0);
        let places: Vec<_> = (0..1000).map(|_| unbounded.try_start("10.0.0.1".parse().unwrap()).unwrap()).collect();
        assert_eq!(places.len(), 1000);
    }
}
