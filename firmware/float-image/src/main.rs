//! The float comparison image: the network the int8 image runs, in f32, run
//! by Burn (`handcount-net`, the ndarray backend, `default-features = false`)
//! with no std and no libc, on the same capture stream on standard input.
//! It prints the float model's count (the most probable, no decision helper)
//! and its logits, the stack and heap the inference used, and, with `time`,
//! the median time of 51 inferences of the capture:
//!
//! ```text
//! view back in (1 of 4)        ... one line per view
//! stack_peak_bytes 14215
//! heap_peak_bytes 992564
//! count 2
//! logits -4.045301 -1.600287 3.7604854 2.1147053 -0.8968029 -4.693467
//! infer_ns_median 21478212     (with `time`)
//! ```
//!
//! A comparison, not the shipped path: it needs a heap (a fixed region in
//! `.bss` under `embedded-alloc`'s allocator, its peak counted), and its
//! weights are the burnpack of the float model (`HANDCOUNT_FIRMWARE_FLOAT_MODEL`,
//! default `models/sphere/model.bpk`; build.rs reads the classes and the
//! Fourier weight from the `train.json` beside it), loaded zero-copy from
//! flash with `BurnpackStore::from_static`. Exit status as the int8 image's
//! (firmware/src/lib.rs), 2 when the embedded model does not load.
#![no_std]
#![no_main]

extern crate alloc;

use alloc::vec::Vec;
use burn::prelude::*;
use burn::store::{BurnpackStore, ModuleSnapshot};
use handcount_core::forward::MAX_VIEW_SIDE;
use handcount_firmware::{COUNT, Failure, HEAP_PEAK, INFER_NS, LOGITS, STACK_PEAK, Spaced, receive, say, say_failure};
use burn::config::Config;
use handcount_net::{CountModel, NetConfig};

#[path = "../../src/linux.rs"]
mod linux;
use linux::sys;

// MODEL (the burnpack), NET_CONFIG and VIEW_SIDE, written by build.rs.
include!(concat!(env!("OUT_DIR"), "/float_model.rs"));

mod heap {
    //! The global allocator: `embedded-alloc`'s linked-list heap over a
    //! fixed region, with the bytes in use and their peak counted.
    use core::alloc::{GlobalAlloc, Layout};
    use core::mem::MaybeUninit;
    use core::sync::atomic::{AtomicUsize, Ordering::Relaxed};

    /// The region's size: more than the inference's peak (the footprint
    /// script reports the peak itself).
    pub const BYTES: usize = 16 << 20;
    static mut MEMORY: [MaybeUninit<u8>; BYTES] = [MaybeUninit::uninit(); BYTES];

    pub struct Counted {
        heap: embedded_alloc::LlffHeap,
        now: AtomicUsize,
        peak: AtomicUsize,
    }

    impl Counted {
        pub const fn new() -> Self {
            Counted { heap: embedded_alloc::LlffHeap::empty(), now: AtomicUsize::new(0), peak: AtomicUsize::new(0) }
        }

        /// Hand the region to the allocator; once, before the first allocation.
        pub fn init(&self) {
            // SAFETY: called once at start-up; MEMORY is used by nothing else.
            unsafe { self.heap.init(core::ptr::addr_of_mut!(MEMORY) as usize, BYTES) }
        }

        pub fn peak(&self) -> usize {
            self.peak.load(Relaxed)
        }

        pub fn in_use(&self) -> usize {
            self.now.load(Relaxed)
        }
    }

    // SAFETY: every call goes to the inner heap; the counters only add up sizes.
    unsafe impl GlobalAlloc for Counted {
        unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
            // SAFETY: the caller's contract, passed on.
            let p = unsafe { self.heap.alloc(layout) };
            if !p.is_null() {
                let now = self.now.fetch_add(layout.size(), Relaxed) + layout.size();
                self.peak.fetch_max(now, Relaxed);
            }
            p
        }
        unsafe fn dealloc(&self, p: *mut u8, layout: Layout) {
            self.now.fetch_sub(layout.size(), Relaxed);
            // SAFETY: the caller's contract, passed on.
            unsafe { self.heap.dealloc(p, layout) }
        }
    }

    /// The image is one thread with no interrupts: a critical section
    /// (what `embedded-alloc` takes around its heap) needs nothing.
    struct SingleThread;
    critical_section::set_impl!(SingleThread);
    // SAFETY: nothing can run concurrently with the code inside the section.
    unsafe impl critical_section::Impl for SingleThread {
        unsafe fn acquire() -> critical_section::RawRestoreState {}
        unsafe fn release(_: critical_section::RawRestoreState) {}
    }
}

/// The prebuilt `alloc` library was compiled to unwind, so its code names
/// the unwinder's entry points; with `panic = "abort"` nothing unwinds and
/// neither is ever called. (The int8 image links no `alloc`.)
#[unsafe(no_mangle)]
extern "C" fn rust_eh_personality() {}

#[unsafe(no_mangle)]
extern "C" fn _Unwind_Resume() -> ! {
    sys::exit(101)
}

#[global_allocator]
static HEAP: heap::Counted = heap::Counted::new();

static mut FRAME: [u8; MAX_VIEW_SIDE * MAX_VIEW_SIDE * 3] = [0; MAX_VIEW_SIDE * MAX_VIEW_SIDE * 3];

/// The model in flash, loaded for the ndarray backend.
fn load(device: &Device) -> Option<CountModel> {
    let mut model = NetConfig::load_binary(NET_CONFIG.as_bytes()).ok()?.init(device);
    let mut store = BurnpackStore::from_static(MODEL);
    model.load_from(&mut store).ok()?;
    Some(model)
}

/// The logits of the tiled `input`, in a frame of its own below the painted
/// stack mark.
#[inline(never)]
fn infer(model: &CountModel, input: &[f32], device: &Device) -> Vec<f32> {
    let side = 2 * VIEW_SIDE;
    let x = Tensor::<4>::from_data(TensorData::new(input.to_vec(), [1, 3, side, side]), device);
    model.forward(x).into_data().try_to_vec::<f32>().unwrap_or_default()
}

/// The entry point after `linux::_start`: one capture from standard input.
extern "C" fn main_linux(sp: *const usize) -> ! {
    HEAP.init();
    // SAFETY: `_start` passes the initial stack pointer.
    let runs = if unsafe { linux::first_arg_is(sp, b"time") } { 51 } else { 0 };
    let mut out = sys::Stdio;
    let status = match count(&mut out, runs) {
        Ok(()) => 0,
        Err(e) => {
            say_failure(&mut out, e);
            e.status()
        }
    };
    sys::exit(status)
}

fn count(out: &mut sys::Stdio, runs: usize) -> Result<(), Failure> {
    #[allow(deprecated)] // the card's backend; burn-ndarray is deprecated upstream for burn-flex
    let device = Device::ndarray();
    let Some(model) = load(&device) else {
        let _ = say!(out, "error: the embedded float model does not load");
        sys::exit(2)
    };
    let _ = say!(out, "# model loaded: {} heap bytes in use", HEAP.in_use());
    let side = 2 * VIEW_SIDE;
    let mut input = alloc::vec![0.0f32; 3 * side * side];
    // SAFETY: single-threaded image, and this is the only reference made.
    let frame = unsafe { &mut *core::ptr::addr_of_mut!(FRAME) };
    receive(out, VIEW_SIDE, frame, |v, _first_row, pixels| {
        // The frame holds exactly one view of VIEW_SIDE (receive checked the
        // side), so each view comes whole, from row 0.
        handcount_net::put_view(&mut input, VIEW_SIDE, v.tile(), pixels);
        Ok(())
    })?;
    let mark = linux::stack::paint();
    let logits = infer(&model, &input, &device);
    let used = linux::stack::used(mark);
    say!(out, "{}{}", STACK_PEAK, used)?;
    say!(out, "{}{}", HEAP_PEAK, HEAP.peak())?;
    let best = (0..logits.len()).max_by(|&a, &b| logits[a].total_cmp(&logits[b])).unwrap_or(0);
    say!(out, "{}{}", COUNT, best)?;
    say!(out, "{}{}", LOGITS, Spaced(&logits))?;
    if runs > 0 {
        let mut times: Vec<u64> = (0..runs)
            .map(|_| {
                let t0 = sys::now_ns();
                core::hint::black_box(infer(&model, &input, &device));
                sys::now_ns() - t0
            })
            .collect();
        times.sort_unstable();
        say!(out, "{}{}", INFER_NS, times[runs / 2])?;
    }
    Ok(())
}
