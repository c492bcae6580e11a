//! Where each tensor of an inference lives in the arena: TensorFlow Lite
//! Micro's greedy planner (each tensor, in turn, at the lowest offset where
//! it overlaps no tensor alive at the same time), with one addition that the
//! first layers of a CNN need: a convolution that writes its output rows in
//! the order it reads its input rows may write over the input rows it has
//! finished with. Its output may then start `gap` bytes below an input that
//! it reads for the last time ([`Overlap`]), overlapping the rest.
//!
//! TFLM places tensors in order of size, largest first; the planner here
//! tries that order, the order of the steps and its reverse, and keeps the
//! smallest arena (the overlaps make the best order depend on the network).

/// Most tensors a plan places: the tiled input and one per layer.
pub const MAX_TENSORS: usize = crate::blob::MAX_LAYERS + 1;
/// Most overlaps: a main and a shortcut input per layer.
pub const MAX_OVERLAPS: usize = 2 * crate::blob::MAX_LAYERS;

/// One tensor: its bytes and the steps that write and last read it
/// (`first <= last`; the input is written at step 0, the planned layers are
/// steps 1, 2, ...).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Lifetime {
    pub len: usize,
    pub first: usize,
    pub last: usize,
}

/// Tensor `below` (the output of the step that reads `above` for the last
/// time) may start `gap` or more bytes below `above`, overlapping it.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Overlap {
    pub below: usize,
    pub above: usize,
    pub gap: usize,
}

/// The bytes an output may start below an input it reads for the last time:
/// a convolution (stride `stride`, kernel `k`, padding `k / 2`) that writes
/// output rows of `out_row` bytes, `out_rows` of them, in order, each only
/// after reading the input rows under it (`in_row` bytes each), needs the
/// input rows from `stride * r - k / 2` on intact while it writes row `r`.
pub const fn overlap_gap(out_row: usize, out_rows: usize, in_row: usize, stride: usize, k: usize) -> usize {
    let mut gap = 0;
    let mut r = 0;
    while r < out_rows {
        let written = out_row * (r + 1);
        let first_needed = (stride * r).saturating_sub(k / 2);
        let kept = in_row * first_needed;
        if written > kept && written - kept > gap {
            gap = written - kept;
        }
        r += 1;
    }
    gap
}

fn alive_together(a: Lifetime, b: Lifetime) -> bool {
    a.first <= b.last && b.first <= a.last
}

/// Whether `t` at offset `at` may share bytes with `u` at `u_at`.
fn compatible(t: usize, at: usize, len: usize, u: usize, u_at: usize, u_len: usize, overlaps: &[Overlap]) -> bool {
    if at + len <= u_at || u_at + u_len <= at {
        return true;
    }
    overlaps.iter().any(|o| {
        (o.below == t && o.above == u && u_at >= at + o.gap) || (o.below == u && o.above == t && at >= u_at + o.gap)
    })
}

/// Orders tried beyond the three named ones.
const SHUFFLES: usize = 64;

/// Place the tensors in `order`; returns the arena's length.
fn place_in(order: &[usize], tensors: &[Lifetime], overlaps: &[Overlap], at: &mut [usize]) -> usize {
    let mut placed = [false; MAX_TENSORS];
    let mut extent = 0;
    for &t in order {
        let lt = tensors[t];
        // The candidates: 0, the end of each placed tensor, and the
        // positions an overlap allows against each placed one.
        let mut best = usize::MAX;
        let mut consider = |c: usize| {
            if c >= best {
                return;
            }
            let fits = (0..tensors.len()).all(|u| {
                !placed[u]
                    || !alive_together(lt, tensors[u])
                    || compatible(t, c, lt.len, u, at[u], tensors[u].len, overlaps)
            });
            if fits {
                best = c;
            }
        };
        consider(0);
        for u in (0..tensors.len()).filter(|&u| placed[u]) {
            consider(at[u] + tensors[u].len);
            for o in overlaps {
                if o.below == t && o.above == u && at[u] >= o.gap {
                    consider(at[u] - o.gap);
                }
                if o.above == t && o.below == u {
                    consider(at[u] + o.gap);
                }
            }
        }
        at[t] = best;
        placed[t] = true;
        extent = extent.max(best + lt.len);
    }
    extent
}

/// Insertion sort (a few dozen tensors; the core's sort would bring 8 KiB
/// of code to a board for it).
fn sort_by_key<K: Ord>(v: &mut [usize], key: impl Fn(usize) -> K) {
    for i in 1..v.len() {
        let mut j = i;
        while j > 0 && key(v[j - 1]) > key(v[j]) {
            v.swap(j - 1, j);
            j -= 1;
        }
    }
}

/// Offsets for `tensors` (written into `at`), the smallest of the three
/// orders; returns the arena's length.
pub fn place(tensors: &[Lifetime], overlaps: &[Overlap], at: &mut [usize]) -> usize {
    let n = tensors.len().min(MAX_TENSORS).min(at.len());
    let (tensors, at) = (&tensors[..n], &mut at[..n]);
    let mut by_birth = [0usize; MAX_TENSORS];
    for (i, o) in by_birth.iter_mut().enumerate().take(n) {
        *o = i;
    }
    let by_birth = &mut by_birth[..n];
    sort_by_key(by_birth, |t| (tensors[t].first, t));
    let mut by_size = [0usize; MAX_TENSORS];
    by_size[..n].copy_from_slice(by_birth);
    sort_by_key(&mut by_size[..n], |t| (core::cmp::Reverse(tensors[t].len), tensors[t].first, t));
    let mut reverse = [0usize; MAX_TENSORS];
    reverse[..n].copy_from_slice(by_birth);
    reverse[..n].reverse();
    let mut best = (usize::MAX, [0usize; MAX_TENSORS]);
    let mut keep = |order: &[usize]| {
        let mut trial = [0usize; MAX_TENSORS];
        let extent = place_in(order, tensors, overlaps, &mut trial[..n]);
        if extent < best.0 {
            best = (extent, trial);
        }
    };
    for order in [&by_size[..n], &*by_birth, &reverse[..n]] {
        keep(order);
    }
    // Then shuffles of the size order (a fixed xorshift, so every plan of a
    // model is the same): the overlaps reward orders no rule names.
    let mut state = 0x9e37_79b9u32;
    for _ in 0..SHUFFLES {
        let mut order = by_size;
        for i in (1..n).rev() {
            state ^= state << 13;
            state ^= state >> 17;
            state ^= state << 5;
            order.swap(i, state as usize % (i + 1));
        }
        keep(&order[..n]);
    }
    at.copy_from_slice(&best.1[..n]);
    best.0
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Any two tensors alive together either share no byte or share them as
    /// an overlap allows.
    fn valid(tensors: &[Lifetime], overlaps: &[Overlap], at: &[usize]) -> bool {
        (0..tensors.len()).all(|t| {
            (0..tensors.len()).all(|u| {
                t == u
                    || !alive_together(tensors[t], tensors[u])
                    || compatible(t, at[t], tensors[t].len, u, at[u], tensors[u].len, overlaps)
            })
        })
    }

    #[test]
    fn a_chain_ping_pongs_and_a_shortcut_keeps_its_block_input() {
        // input -> a -> b, with a read again at c (a block's shortcut).
        let t = [
            Lifetime { len: 100, first: 0, last: 1 },
            Lifetime { len: 80, first: 1, last: 3 },
            Lifetime { len: 80, first: 2, last: 3 },
            Lifetime { len: 80, first: 3, last: 4 },
        ];
        let mut at = [0; 4];
        let extent = place(&t, &[], &mut at);
        assert!(valid(&t, &[], &at));
        // Three of 80 alive at step 3, or the input and one: 240.
        assert_eq!(extent, 240);
    }

    #[test]
    fn an_output_may_write_over_the_input_rows_it_has_read() {
        // A stride-2 3x3 convolution of a 4-row input of 12-byte rows into
        // two rows of 16 bytes: row 0 needs input rows 0.., row 1 rows 1..
        let gap = overlap_gap(16, 2, 12, 2, 3);
        assert_eq!(gap, 32 - 12); // after row 1, 32 bytes written, input row 0 done
        let t = [Lifetime { len: 48, first: 0, last: 1 }, Lifetime { len: 32, first: 1, last: 2 }];
        let o = [Overlap { below: 1, above: 0, gap }];
        let mut at = [0; 2];
        let extent = place(&t, &o, &mut at);
        assert!(valid(&t, &o, &at));
        assert_eq!((at[1], at[0], extent), (0, 20, 68), "the output 20 bytes below the input, not beside it (80)");
        // Without the overlap they sit side by side.
        assert_eq!(place(&t, &[], &mut at), 80);
    }
}
