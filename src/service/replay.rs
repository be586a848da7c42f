//! The retry rule: each client's latest state-changing reply, kept so that
//! a retried request gets the first reply and is not applied twice.

use std::collections::HashMap;

/// What the cache says about an incoming `(client, seq)`.
#[derive(Debug, PartialEq, Eq)]
pub enum Lookup<'a> {
    /// A retry of the client's latest request: send these bytes again.
    Replay(&'a [u8]),
    /// Older than the client's latest request, whose `seq` this is.
    Stale(u64),
    /// Not seen before: apply it.
    New,
}

#[derive(Debug)]
struct Entry {
    seq: u64,
    reply: Vec<u8>,
    last_used: u64,
}

/// The latest state-changing reply of up to `capacity` clients; the client
/// heard from least recently is forgotten first.
#[derive(Debug)]
pub struct ReplayCache {
    entries: HashMap<String, Entry>,
    capacity: usize,
    clock: u64,
    bytes: u64,
}

impl ReplayCache {
    /// An empty cache for up to `capacity` clients (at least one).
    pub fn new(capacity: usize) -> Self {
        ReplayCache {
            entries: HashMap::new(),
            capacity: capacity.max(1),
            clock: 0,
            bytes: 0,
        }
    }

    /// Bytes the kept replies and client ids hold.
    pub fn bytes(&self) -> u64 {
        self.bytes
    }

    /// Looks up request `seq` of `client`.
    pub fn lookup(&mut self, client: &str, seq: u64) -> Lookup<'_> {
        self.clock += 1;
        match self.entries.get_mut(client) {
            Some(entry) if entry.seq == seq => {
                entry.last_used = self.clock;
                Lookup::Replay(&entry.reply)
            }
            Some(entry) if entry.seq > seq => Lookup::Stale(entry.seq),
            _ => Lookup::New,
        }
    }

    /// Records `reply` as `client`'s answer to request `seq`.
    pub fn record(&mut self, client: &str, seq: u64, reply: Vec<u8>) {
        self.clock += 1;
        if !self.entries.contains_key(client) && self.entries.len() >= self.capacity {
            let oldest = self
                .entries
                .iter()
                .min_by_key(|(_, e)| e.last_used)
                .map(|(name, _)| name.clone());
            if let Some(name) = oldest {
                self.forget(&name);
            }
        }
        self.forget(client);
        self.bytes += entry_bytes(client, &reply);
        self.entries.insert(
            client.to_string(),
            Entry {
                seq,
                reply,
                last_used: self.clock,
            },
        );
    }

    fn forget(&mut self, client: &str) {
        if let Some(entry) = self.entries.remove(client) {
            self.bytes -= entry_bytes(client, &entry.reply);
        }
    }
}

/// What one entry holds: its reply, its client id and their book-keeping.
fn entry_bytes(client: &str, reply: &[u8]) -> u64 {
    (reply.len() + client.len() + 64) as u64
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_retry_replays_an_older_seq_is_stale_a_newer_is_new() {
        let mut cache = ReplayCache::new(4);
        assert_eq!(cache.lookup("a", 1), Lookup::New);
        cache.record("a", 1, b"one".to_vec());
        assert_eq!(cache.lookup("a", 1), Lookup::Replay(b"one"));
        assert_eq!(cache.lookup("b", 1), Lookup::New);
        cache.record("a", 5, b"five".to_vec());
        assert_eq!(cache.lookup("a", 3), Lookup::Stale(5));
        assert_eq!(cache.lookup("a", 6), Lookup::New);
    }

    #[test]
    fn the_least_recently_heard_client_is_forgotten_first() {
        let mut cache = ReplayCache::new(2);
        cache.record("a", 1, vec![1]);
        cache.record("b", 1, vec![2]);
        assert_eq!(cache.lookup("a", 1), Lookup::Replay(&[1]));
        cache.record("c", 1, vec![3]);
        assert_eq!(cache.lookup("b", 1), Lookup::New);
        assert_eq!(cache.lookup("a", 1), Lookup::Replay(&[1]));
        assert_eq!(cache.lookup("c", 1), Lookup::Replay(&[3]));
    }
}
