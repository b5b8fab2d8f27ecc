//! Plan-time memory planning: intermediate tensors share buffers when their lifetimes do
//! not overlap.
//!
//! A lifetime is the inclusive range of dispatch indices from the one that writes a
//! tensor to the last one that reads it. Two tensors used by the same dispatch therefore
//! always overlap and never share a buffer, which is exactly wgpu's rule against binding
//! one buffer read-only and read-write in one dispatch.

/// One tensor's need: bytes, and the dispatches `first..=last` during which it is live.
#[derive(Clone, Copy, Debug)]
pub struct Lifetime {
    pub bytes: u64,
    pub first: usize,
    pub last: usize,
}

/// The result of planning: a slot per tensor and a size per slot.
#[derive(Clone, Debug, Default)]
pub struct Assignment {
    /// `slot_of[i]` is the slot (buffer) of tensor `i`.
    pub slot_of: Vec<usize>,
    /// Size in bytes of each slot: the largest tensor it holds.
    pub slot_bytes: Vec<u64>,
}

impl Assignment {
    /// Total bytes of all slots.
    pub fn total_bytes(&self) -> u64 {
        self.slot_bytes.iter().sum()
    }
}

/// Greedy best-fit assignment in order of first use.
///
/// A tensor takes the smallest free slot that already fits it; failing that, the largest
/// free slot (which grows); failing that, a new slot.
pub fn assign(lifetimes: &[Lifetime]) -> Assignment {
    let mut order: Vec<usize> = (0..lifetimes.len()).collect();
    order.sort_by_key(|&i| (lifetimes[i].first, std::cmp::Reverse(lifetimes[i].bytes)));
    let mut slot_of = vec![usize::MAX; lifetimes.len()];
    let mut slot_bytes: Vec<u64> = Vec::new();
    // For each slot, the last dispatch at which its current occupant is live.
    let mut busy_until: Vec<usize> = Vec::new();
    for i in order {
        let t = lifetimes[i];
        let free = (0..slot_bytes.len()).filter(|&s| busy_until[s] < t.first);
        let fitting = free
            .clone()
            .filter(|&s| slot_bytes[s] >= t.bytes)
            .min_by_key(|&s| slot_bytes[s]);
        let slot = match fitting.or_else(|| free.max_by_key(|&s| slot_bytes[s])) {
            Some(s) => s,
            None => {
                slot_bytes.push(0);
                busy_until.push(0);
                slot_bytes.len() - 1
            }
        };
        slot_bytes[slot] = slot_bytes[slot].max(t.bytes);
        busy_until[slot] = t.last;
        slot_of[i] = slot;
    }
    Assignment {
        slot_of,
        slot_bytes,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn lt(bytes: u64, first: usize, last: usize) -> Lifetime {
        Lifetime { bytes, first, last }
    }

    fn overlaps(a: Lifetime, b: Lifetime) -> bool {
        a.first <= b.last && b.first <= a.last
    }

    #[test]
    fn live_tensors_never_share_a_slot() {
        let mut rng = crate::testing::Rng::new(crate::testing::seed());
        for _ in 0..200 {
            let n = 1 + rng.below(30);
            let ts: Vec<Lifetime> = (0..n)
                .map(|_| {
                    let first = rng.below(20);
                    lt(1 + rng.below(1000) as u64, first, first + rng.below(6))
                })
                .collect();
            let a = assign(&ts);
            for i in 0..n {
                assert!(a.slot_bytes[a.slot_of[i]] >= ts[i].bytes);
                for j in 0..i {
                    if a.slot_of[i] == a.slot_of[j] {
                        assert!(
                            !overlaps(ts[i], ts[j]),
                            "{:?} and {:?} share a slot",
                            ts[i],
                            ts[j]
                        );
                    }
                }
            }
        }
    }

    #[test]
    fn a_chain_reuses_two_buffers() {
        // x0 -> x1 -> x2 -> ... : each dispatch reads one tensor and writes the next.
        let ts: Vec<Lifetime> = (0..10).map(|i| lt(100, i, i + 1)).collect();
        let a = assign(&ts);
        assert_eq!(a.slot_bytes.len(), 2, "{a:?}");
        assert_eq!(a.total_bytes(), 200);
    }
}
