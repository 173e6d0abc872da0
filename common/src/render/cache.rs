//! A thread-safe cache of prepared cells with a byte budget and LRU
//! eviction, for the single-process and reference renderers.
//!
//! Invariants:
//! - the bytes held never exceed the budget after an insertion returns,
//!   except that the cell just inserted is always kept (a budget below one
//!   cell still renders, one cell at a time);
//! - a cache never changes a pixel: it only decides how often a cell is
//!   loaded, and every load of a cell gives the same voxels.

use std::collections::{BTreeMap, HashMap};
use std::hash::{BuildHasherDefault, Hasher};
use std::sync::{Arc, Mutex};

use crate::cell::CellId;
use crate::render::sample::PreparedCell;
use crate::source::{CellSource, SourceError};
use crate::tf::Lut;

/// A fast hasher for small integer keys (cell ids).
#[derive(Default, Clone, Copy, Debug)]
pub struct IdHasher(u64);

impl Hasher for IdHasher {
    fn finish(&self) -> u64 {
        self.0
    }

    fn write(&mut self, bytes: &[u8]) {
        for &b in bytes {
            self.0 = (self.0 ^ u64::from(b)).wrapping_mul(0x100_0000_01b3);
        }
    }

    fn write_u32(&mut self, n: u32) {
        self.0 = (u64::from(n) ^ self.0).wrapping_mul(0x9E37_79B9_7F4A_7C15);
    }

    fn write_u64(&mut self, n: u64) {
        self.0 = (n ^ self.0).wrapping_mul(0x9E37_79B9_7F4A_7C15);
    }
}

/// Map keyed by cell ids.
pub type IdMap<K, V> = HashMap<K, V, BuildHasherDefault<IdHasher>>;

/// Counters of a cell cache.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct CacheStats {
    /// Requests served from the cache.
    pub hits: u64,
    /// Cells loaded from the source.
    pub loads: u64,
    /// Cells evicted.
    pub evictions: u64,
    /// Bytes held now.
    pub bytes: u64,
    /// Most bytes ever held.
    pub peak_bytes: u64,
}

#[derive(Debug, Default)]
struct Inner {
    map: IdMap<CellId, (Arc<PreparedCell>, u64)>,
    lru: BTreeMap<u64, CellId>,
    tick: u64,
    stats: CacheStats,
}

/// Prepared cells of one source under a byte budget.
#[derive(Debug)]
pub struct CellCache {
    budget_bytes: usize,
    lut: Option<Arc<Lut>>,
    inner: Mutex<Inner>,
}

impl CellCache {
    /// A cache of at most `budget_bytes`; cells get occupancy masks for
    /// `lut` when one is given.
    pub fn new(budget_bytes: usize, lut: Option<Arc<Lut>>) -> CellCache {
        CellCache {
            budget_bytes,
            lut,
            inner: Mutex::new(Inner::default()),
        }
    }

    /// The counters so far.
    pub fn stats(&self) -> CacheStats {
        self.lock().stats
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, Inner> {
        // A panic while holding the lock leaves consistent data (each
        // operation completes its bookkeeping before it can fail).
        self.inner.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// The prepared cell `id`, loading it from `source` on a miss.
    pub fn get(
        &self,
        source: &dyn CellSource,
        id: CellId,
    ) -> Result<Arc<PreparedCell>, SourceError> {
        {
            let mut inner = self.lock();
            inner.tick += 1;
            let tick = inner.tick;
            if let Some((cell, last)) = inner.map.get_mut(&id) {
                let cell = Arc::clone(cell);
                let old = std::mem::replace(last, tick);
                inner.lru.remove(&old);
                inner.lru.insert(tick, id);
                inner.stats.hits += 1;
                return Ok(cell);
            }
        }
        // Load outside the lock so other threads keep rendering.
        let raw = source.load_cell(id)?;
        let cell = Arc::new(PreparedCell::new(&raw, self.lut.as_deref()));
        let size = cell.size_bytes() as u64;
        let mut inner = self.lock();
        inner.stats.loads += 1;
        if let Some((existing, _)) = inner.map.get(&id) {
            // Another thread loaded it meanwhile; both copies are equal.
            return Ok(Arc::clone(existing));
        }
        inner.tick += 1;
        let tick = inner.tick;
        inner.map.insert(id, (Arc::clone(&cell), tick));
        inner.lru.insert(tick, id);
        inner.stats.bytes += size;
        while inner.stats.bytes > self.budget_bytes as u64 && inner.map.len() > 1 {
            let Some((&oldest, &victim)) = inner.lru.iter().next() else {
                break;
            };
            inner.lru.remove(&oldest);
            if let Some((gone, _)) = inner.map.remove(&victim) {
                inner.stats.bytes -= gone.size_bytes() as u64;
                inner.stats.evictions += 1;
            }
        }
        inner.stats.peak_bytes = inner.stats.peak_bytes.max(inner.stats.bytes);
        Ok(cell)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::source::VolumeSource;
    use crate::volume::{Volume, VoxelData};
    use glam::{UVec3, Vec3};

    #[test]
    fn budget_is_kept_and_lru_evicts_oldest() {
        let dims = UVec3::splat(16);
        let vol = Volume::new(dims, Vec3::ONE, VoxelData::U8(vec![7; 4096])).unwrap();
        let src = VolumeSource::new(Arc::new(vol), 4, "t").unwrap();
        let one = PreparedCell::new(&src.load_cell(CellId(0)).unwrap(), None).size_bytes();
        let cache = CellCache::new(one * 3, None);
        for i in 0..10 {
            cache.get(&src, CellId(i)).unwrap();
            assert!(cache.stats().bytes <= (one * 3) as u64);
        }
        // Cells 7, 8, 9 remain: 9 is a hit, 0 is a reload.
        cache.get(&src, CellId(9)).unwrap();
        assert_eq!(cache.stats().hits, 1);
        cache.get(&src, CellId(0)).unwrap();
        assert_eq!(cache.stats().loads, 11);
        // A budget below one cell still works.
        let tiny = CellCache::new(1, None);
        tiny.get(&src, CellId(3)).unwrap();
        tiny.get(&src, CellId(4)).unwrap();
        assert_eq!(tiny.stats().evictions, 1);
    }
}
