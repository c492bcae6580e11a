//! The sizes the core is built for, in one place: what the blob parser
//! accepts, what the plan holds and what the arena is sized for (re-exported
//! by [`crate::forward`], which plans within them).

/// Largest view side the arena is sized for.
pub const MAX_VIEW_SIDE: usize = 64;
/// Most classes (counts) a model may have.
pub const MAX_CLASSES: usize = 16;
/// The tiled input: `3 * (2 * MAX_VIEW_SIDE)^2` bytes.
pub const INPUT_LEN: usize = 3 * (2 * MAX_VIEW_SIDE) * (2 * MAX_VIEW_SIDE);
/// The largest feature map a layer may write (the blob parser refuses a
/// larger one): the stem's output at the largest view side with 16
/// channels, `(MAX_VIEW_SIDE)^2 * 16`.
pub const WIDE_LEN: usize = MAX_VIEW_SIDE * MAX_VIEW_SIDE * 16;
/// Bytes of an arena that runs every model the core plans, with any kernels
/// (the x86 SIMD kernels' plans share no bytes between tensors: the input
/// and the widest map side by side), 114,688. A board's arena is what its
/// model's plan needs ([`crate::forward::Plan::arena_len`]).
pub const ARENA_LEN: usize = INPUT_LEN + WIDE_LEN;
/// Output channels of all layers together that a plan holds biases and
/// multipliers for (the default network has 814, one with a stride-1 block
/// after every down block, `--depth 1,1,1`, 1,070).
pub const PLAN_CHANNELS: usize = 1280;
