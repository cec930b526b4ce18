//! A small least-recently-used cache keyed by a neutral mesh's vertices (sha256 of their bytes):
//! what is built once per neutral (identity features, ARKit rigs) and reused by later requests.

use sha2::{Digest, Sha256};
use std::collections::VecDeque;
use std::sync::{Mutex, MutexGuard};

/// sha256 of the vertices' little-endian bytes.
pub fn vertex_hash(vertices: &[[f32; 3]]) -> [u8; 32] {
    let mut h = Sha256::new();
    for v in vertices {
        for x in v {
            h.update(x.to_le_bytes());
        }
    }
    h.finalize().into()
}

/// A least-recently-used map from vertex hashes to values, holding at most `capacity`.
#[derive(Debug)]
pub struct NeutralCache<V> {
    capacity: usize,
    entries: Mutex<VecDeque<([u8; 32], V)>>,
}

impl<V: Clone> NeutralCache<V> {
    /// An empty cache of `capacity` entries (0: nothing is kept).
    pub fn new(capacity: usize) -> Self {
        Self {
            capacity,
            entries: Mutex::new(VecDeque::new()),
        }
    }

    // A panic while the lock was held cannot leave the deque half-written (every change is one
    // call), so a poisoned lock is safe to keep using.
    fn lock(&self) -> MutexGuard<'_, VecDeque<([u8; 32], V)>> {
        self.entries.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// The value under `key`, now the most recently used.
    pub fn get(&self, key: &[u8; 32]) -> Option<V> {
        let mut entries = self.lock();
        let at = entries.iter().position(|(k, _)| k == key)?;
        let entry = entries.remove(at)?;
        let value = entry.1.clone();
        entries.push_front(entry);
        Some(value)
    }

    /// Keep `value` under `key`, dropping the least recently used entry when full.
    pub fn put(&self, key: [u8; 32], value: V) {
        if self.capacity == 0 {
            return;
        }
        let mut entries = self.lock();
        entries.retain(|(k, _)| *k != key);
        entries.push_front((key, value));
        entries.truncate(self.capacity);
    }

    /// The cached value of `vertices`, or `build`'s (then cached; an error is not cached).
    pub fn get_or_try_insert<E>(
        &self,
        vertices: &[[f32; 3]],
        build: impl FnOnce() -> Result<V, E>,
    ) -> Result<V, E> {
        let key = vertex_hash(vertices);
        if let Some(value) = self.get(&key) {
            return Ok(value);
        }
        let value = build()?;
        self.put(key, value.clone());
        Ok(value)
    }

    /// Entries held now.
    pub fn len(&self) -> usize {
        self.lock().len()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    pub fn capacity(&self) -> usize {
        self.capacity
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn mesh(x: f32) -> Vec<[f32; 3]> {
        vec![[x, 0.0, 1.0], [0.5, x, 2.0]]
    }

    #[test]
    fn hash_changes_with_any_coordinate() {
        let a = vertex_hash(&mesh(1.0));
        assert_eq!(a, vertex_hash(&mesh(1.0)));
        assert_ne!(a, vertex_hash(&mesh(1.0 + f32::EPSILON)));
        assert_ne!(a, vertex_hash(&mesh(1.0)[..1]));
    }

    #[test]
    fn least_recently_used_is_dropped_first() {
        let cache = NeutralCache::new(2);
        let builds = std::cell::Cell::new(0);
        let build = |v: u32| {
            builds.set(builds.get() + 1);
            Ok::<_, ()>(v)
        };
        assert_eq!(cache.get_or_try_insert(&mesh(1.0), || build(1)), Ok(1));
        assert_eq!(cache.get_or_try_insert(&mesh(2.0), || build(2)), Ok(2));
        // touch 1, so 2 is the least recently used when 3 arrives
        assert_eq!(cache.get_or_try_insert(&mesh(1.0), || build(99)), Ok(1));
        assert_eq!(cache.get_or_try_insert(&mesh(3.0), || build(3)), Ok(3));
        assert_eq!(builds.get(), 3);
        assert_eq!(cache.len(), 2);
        assert_eq!(cache.get(&vertex_hash(&mesh(2.0))), None);
        assert_eq!(cache.get(&vertex_hash(&mesh(1.0))), Some(1));
    }

    #[test]
    fn errors_are_not_cached_and_zero_capacity_keeps_nothing() {
        let cache = NeutralCache::<u32>::new(0);
        assert_eq!(
            cache.get_or_try_insert(&mesh(1.0), || Err::<u32, _>("no")),
            Err("no")
        );
        assert_eq!(
            cache.get_or_try_insert(&mesh(1.0), || Ok::<_, ()>(5)),
            Ok(5)
        );
        assert!(cache.is_empty());
    }
}
