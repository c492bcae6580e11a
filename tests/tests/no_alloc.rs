//! The inference path allocates nothing: a counting global allocator watches
//! this thread while four views go in, the core infers and decides.

use handcount::dataset::{self, LoadOptions};
use handcount_core::View;
use handcount_core::blob::Model;
use handcount_core::decide::{CostModel, Prior, decide};
use handcount_core::forward::{self, Arena, Kernels, MAX_CLASSES, MAX_VIEW_SIDE, Plan};
use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::sync::atomic::{AtomicUsize, Ordering};

struct Counting;

static ALLOCATIONS: AtomicUsize = AtomicUsize::new(0);
thread_local! {
    static WATCHING: Cell<bool> = const { Cell::new(false) };
}

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        if WATCHING.with(Cell::get) {
            ALLOCATIONS.fetch_add(1, Ordering::SeqCst);
        }
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

#[test]
fn one_inference_allocates_nothing() {
    let root = std::path::PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..");
    let bytes = std::fs::read(root.join("models/sphere.hcm")).expect("the shipped sphere blob");
    let set = dataset::load(&root.join("tests/golden/sphere"), &LoadOptions::default()).unwrap();
    let mut arena = Box::new(Arena::new());
    // Storage the caller provides: the plan and the packed weights.
    let mut plan: Box<Plan> = Box::new(Plan::EMPTY);
    let mut packed = vec![0u8; 256 * 1024];

    WATCHING.with(|w| w.set(true));
    let model = Model::parse(&bytes, MAX_VIEW_SIDE, MAX_CLASSES).unwrap();
    let n = forward::pack_weights(&model, &mut packed).unwrap();
    plan.prepare(&model, Kernels::best(), &packed[..n]).unwrap();
    for v in View::ALL {
        arena.put_view(&plan, v, &set.pixels[0][v.index()]).unwrap();
    }
    let logits = arena.infer(&plan).unwrap();
    let decision = decide(&logits, &CostModel::default(), &Prior::UNIFORM);
    WATCHING.with(|w| w.set(false));

    assert!(decision.count < MAX_CLASSES);
    assert_eq!(ALLOCATIONS.load(Ordering::SeqCst), 0, "heap allocations on the inference path");
}
