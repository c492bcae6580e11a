//! The three products of a training convolution over plain `f32` slices
//! (NCHW, weights `[c_out, c_in, k, k]`, no groups, no dilation, square
//! kernel, stride and padding), each as im2col plus one matrix product per
//! image (the `gemm` crate), and a slow reference per product beside them
//! (plain loops, written from the definition) that the tests hold the fast
//! ones to.
//!
//! With `cols` the `[c_in * k * k, oh * ow]` patch matrix of one image
//! (`im2col`, zero where a tap falls in the padding) and `W` the weights as
//! `[c_out, c_in * k * k]`:
//! - forward: `y = W · cols`;
//! - input gradient: `dx = col2im(W^T · dy)` (col2im adds every patch entry
//!   back onto the pixel it was read from, the adjoint of im2col);
//! - weight gradient: `dW = sum over images of dy · cols^T`.
//!
//! At strides above 1 an image is first split into its stride phases
//! ([`split_phases`]), so that im2col copies runs of pixels where it would
//! gather every `s`-th one, and col2im adds into the phases and interleaves
//! them back once. Each thread keeps its buffers from call to call.
//!
//! Images are independent in the first two, so they run in parallel
//! (rayon); the weight gradient sums fixed chunks of images in a fixed order,
//! so every product is the same whatever the number of threads.

use alloc::vec;
use alloc::vec::Vec;
use rayon::prelude::*;

/// The shape of one convolution: what every product needs to know.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ConvGeometry {
    pub batch: usize,
    pub c_in: usize,
    pub height: usize,
    pub width: usize,
    pub c_out: usize,
    pub kernel: usize,
    pub stride: usize,
    pub padding: usize,
}

impl ConvGeometry {
    pub fn out_height(&self) -> usize {
        (self.height + 2 * self.padding - self.kernel) / self.stride + 1
    }
    pub fn out_width(&self) -> usize {
        (self.width + 2 * self.padding - self.kernel) / self.stride + 1
    }
    /// Rows of the patch matrix: one per input channel and tap.
    fn col_rows(&self) -> usize {
        self.c_in * self.kernel * self.kernel
    }
    fn out_pixels(&self) -> usize {
        self.out_height() * self.out_width()
    }
    fn in_pixels(&self) -> usize {
        self.height * self.width
    }
    /// A 1x1 convolution at stride 1 without padding reads the image as its
    /// own patch matrix.
    fn cols_are_input(&self) -> bool {
        self.kernel == 1 && self.stride == 1 && self.padding == 0
    }
    /// Rows and columns of one stride phase of an input plane (its pixels
    /// `(s * r + py, s * c + px)` for one `(py, px)`): the plane's sides over
    /// the stride, rounded up. At stride 1 the plane itself.
    fn phase_side(&self) -> (usize, usize) {
        (self.height.div_ceil(self.stride), self.width.div_ceil(self.stride))
    }
    /// Length of one image split into its stride phases; 0 at stride 1,
    /// where the image is its own one phase.
    fn phases_len(&self) -> usize {
        let (ph, pw) = self.phase_side();
        if self.stride == 1 { 0 } else { self.c_in * self.stride * self.stride * ph * pw }
    }
    /// Length of one image's patch matrix; 0 where the image is its own.
    fn cols_len(&self) -> usize {
        if self.cols_are_input() { 0 } else { self.col_rows() * self.out_pixels() }
    }
    /// Lengths of the input, the weights and the output.
    pub fn lengths(&self) -> (usize, usize, usize) {
        (
            self.batch * self.c_in * self.in_pixels(),
            self.c_out * self.col_rows(),
            self.batch * self.c_out * self.out_pixels(),
        )
    }
    /// Output columns `ox` whose tap `kx` reads inside the image: `lo..hi`.
    fn valid_columns(&self, kx: usize) -> (usize, usize) {
        let ow = self.out_width();
        // ix = ox * stride + kx - padding must lie in 0..width.
        let lo = self.padding.saturating_sub(kx).div_ceil(self.stride);
        let reach = (self.width + self.padding).saturating_sub(kx); // ix < width <=> ox * stride < reach
        let hi = reach.div_ceil(self.stride).min(ow);
        (lo.min(hi), hi)
    }
    /// Every output row `oy` of every patch-matrix row `row` (one input
    /// channel and tap): `visit(row, oy, lo..hi, read)`, where the entries
    /// `lo..hi` of that output row read inside the image, in order from
    /// `read = Some((phase, start))` on: the phase plane's entries `start..`
    /// (the planes being the image's stride phases, or at stride 1 its
    /// channels). `None`: the whole output row reads the padding (and so do
    /// its entries outside `lo..hi`).
    fn runs(&self, mut visit: impl FnMut(usize, usize, (usize, usize), Option<(usize, usize)>)) {
        let (oh, k, s, p) = (self.out_height(), self.kernel, self.stride, self.padding);
        let (_, pw) = self.phase_side();
        for ci in 0..self.c_in {
            for ky in 0..k {
                for kx in 0..k {
                    let row = (ci * k + ky) * k + kx;
                    let (lo, hi) = self.valid_columns(kx);
                    let ix = (lo * s + kx).saturating_sub(p);
                    for oy in 0..oh {
                        let iy = (oy * s + ky) as isize - p as isize;
                        let read = (iy >= 0 && iy < self.height as isize && lo < hi).then(|| {
                            let iy = iy as usize;
                            ((ci * s + iy % s) * s + ix % s, (iy / s) * pw + ix / s)
                        });
                        visit(row, oy, (lo, hi), read);
                    }
                }
            }
        }
    }
}

/// One image's channels split into their stride phases (`s * s` planes a
/// channel, `phase_side` each, channel-major): every tap then reads one
/// phase's pixels one after the other, so im2col copies runs instead of
/// gathering every `s`-th pixel. The planes' entries past the image (odd
/// sides) are left as they were: no tap reads them.
fn split_phases(g: &ConvGeometry, image: &[f32], phases: &mut [f32]) {
    let (s, (ph, pw)) = (g.stride, g.phase_side());
    for (ci, plane) in image.chunks_exact(g.in_pixels()).enumerate() {
        for (iy, src) in plane.chunks_exact(g.width).enumerate() {
            let at = |px: usize| (((ci * s + iy % s) * s + px) * ph + iy / s) * pw;
            if s == 2 {
                let (even, odd) = phases[at(0)..].split_at_mut(ph * pw);
                for ((e, o), pair) in even.iter_mut().zip(odd.iter_mut()).zip(src.chunks_exact(2)) {
                    *e = pair[0];
                    *o = pair[1];
                }
                if g.width % 2 == 1 {
                    even[g.width / 2] = src[g.width - 1];
                }
            } else {
                for (ix, v) in src.iter().enumerate() {
                    phases[at(ix % s) + ix / s] = *v;
                }
            }
        }
    }
}

/// The inverse of [`split_phases`]: every pixel of `image` written from its phase.
fn merge_phases(g: &ConvGeometry, phases: &[f32], image: &mut [f32]) {
    let (s, (ph, pw)) = (g.stride, g.phase_side());
    let width = g.width;
    for (ci, plane) in image.chunks_exact_mut(g.in_pixels()).enumerate() {
        for (iy, dst) in plane.chunks_exact_mut(width).enumerate() {
            let at = |px: usize| (((ci * s + iy % s) * s + px) * ph + iy / s) * pw;
            if s == 2 {
                let (even, odd) = phases[at(0)..].split_at(ph * pw);
                for ((e, o), pair) in even.iter().zip(odd).zip(dst.chunks_exact_mut(2)) {
                    pair[0] = *e;
                    pair[1] = *o;
                }
                if width % 2 == 1 {
                    dst[width - 1] = even[width / 2];
                }
            } else {
                for (ix, d) in dst.iter_mut().enumerate() {
                    *d = phases[at(ix % s) + ix / s];
                }
            }
        }
    }
}

/// One image's patch matrix into `cols` (`col_rows x out_pixels`) from its
/// stride phases (at stride 1 the image itself): every entry written, zero
/// where a tap reads the padding.
fn im2col(g: &ConvGeometry, planes: &[f32], cols: &mut [f32]) {
    let (ow, op) = (g.out_width(), g.out_pixels());
    let (ph, pw) = g.phase_side();
    g.runs(|row, oy, (lo, hi), read| {
        let dst = &mut cols[row * op + oy * ow..][..ow];
        match read {
            None => dst.fill(0.0),
            Some((phase, start)) => {
                dst[..lo].fill(0.0);
                dst[hi..].fill(0.0);
                dst[lo..hi].copy_from_slice(&planes[phase * ph * pw + start..][..hi - lo]);
            }
        }
    });
}

/// The adjoint of [`im2col`]: every patch entry added onto its pixel of
/// `planes` (the image's stride phases, or the image at stride 1), which the
/// caller zeroed.
fn col2im(g: &ConvGeometry, cols: &[f32], planes: &mut [f32]) {
    let (ow, op) = (g.out_width(), g.out_pixels());
    let (ph, pw) = g.phase_side();
    g.runs(|row, oy, (lo, hi), read| {
        let Some((phase, start)) = read else { return };
        let src = &cols[row * op + oy * ow + lo..][..hi - lo];
        for (d, v) in planes[phase * ph * pw + start..][..hi - lo].iter_mut().zip(src) {
            *d += *v;
        }
    });
}

/// One image's patch matrix: the image itself where it is its own, else
/// built in `cols` (through `phases` at strides above 1).
fn patches<'a>(g: &ConvGeometry, image: &'a [f32], phases: &mut [f32], cols: &'a mut [f32]) -> &'a [f32] {
    if g.cols_are_input() {
        return image;
    }
    if g.stride == 1 {
        im2col(g, image, cols);
    } else {
        split_phases(g, image, phases);
        im2col(g, phases, cols);
    }
    cols
}

/// A thread's buffers for one image's stride phases and patch matrix,
/// kept from call to call: allocating and zeroing them per image was about
/// a tenth of a training step.
#[derive(Default)]
struct Scratch {
    phases: Vec<f32>,
    cols: Vec<f32>,
}

std::thread_local! {
    static SCRATCH: core::cell::RefCell<Scratch> = core::cell::RefCell::new(Scratch::default());
}

/// `f` with this thread's buffers cut to `g`'s lengths (their contents
/// whatever the last call left); fresh buffers if the thread's are in use.
fn with_scratch<R>(g: &ConvGeometry, f: impl FnOnce(&mut [f32], &mut [f32]) -> R) -> R {
    let (lp, lc) = (g.phases_len(), g.cols_len());
    SCRATCH.with(|cell| match cell.try_borrow_mut() {
        Ok(mut scratch) => {
            let Scratch { phases, cols } = &mut *scratch;
            for (buffer, len) in [(&mut *phases, lp), (&mut *cols, lc)] {
                if buffer.len() < len {
                    buffer.resize(len, 0.0);
                }
            }
            f(&mut phases[..lp], &mut cols[..lc])
        }
        Err(_) => f(&mut vec![0.0; lp], &mut vec![0.0; lc]),
    })
}

/// `dst (m x n) = lhs (m x k) · rhs (k x n)`, or `dst += ...` with
/// `accumulate`; each matrix given by its pointer, row stride and column
/// stride (in elements). One thread: the callers split the work.
///
/// # Safety
/// Every index `r * rs + c * cs` of each matrix's extent must lie inside the
/// slice its pointer came from, and `dst` must not alias `lhs` or `rhs`.
#[allow(clippy::too_many_arguments)]
unsafe fn matmul(
    (m, n, k): (usize, usize, usize),
    dst: (*mut f32, isize, isize),
    lhs: (*const f32, isize, isize),
    rhs: (*const f32, isize, isize),
    accumulate: bool,
) {
    // gemm's convention: dst = alpha * dst + beta * lhs · rhs, strides as
    // (column, row).
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst.0,
            dst.2,
            dst.1,
            accumulate,
            lhs.0,
            lhs.2,
            lhs.1,
            rhs.0,
            rhs.2,
            rhs.1,
            if accumulate { 1.0 } else { 0.0 },
            1.0,
            false,
            false,
            false,
            gemm::Parallelism::None,
        )
    }
}

fn check_lengths(g: &ConvGeometry, x: usize, w: usize, y: usize) {
    let (lx, lw, ly) = g.lengths();
    assert!(x == lx && w == lw && y == ly, "conv {g:?}: slices of {x} / {w} / {y}, expected {lx} / {lw} / {ly}");
    assert!(
        g.kernel > 0 && g.stride > 0 && g.height + 2 * g.padding >= g.kernel && g.width + 2 * g.padding >= g.kernel
    );
}

/// The forward product: `y [batch, c_out, oh, ow]` from `x` and `weight`.
pub fn forward(g: &ConvGeometry, x: &[f32], weight: &[f32]) -> Vec<f32> {
    let mut y = vec![0.0; g.lengths().2];
    check_lengths(g, x.len(), weight.len(), y.len());
    let (rows, op, ip) = (g.col_rows(), g.out_pixels(), g.in_pixels());
    y.par_chunks_mut(g.c_out * op).zip(x.par_chunks(g.c_in * ip)).for_each(|(out, image)| {
        with_scratch(g, |phases, cols| {
            let cols = patches(g, image, phases, cols);
            // SAFETY: out is c_out x op, weight c_out x rows, cols rows x op, all row-major.
            unsafe {
                matmul(
                    (g.c_out, op, rows),
                    (out.as_mut_ptr(), op as isize, 1),
                    (weight.as_ptr(), rows as isize, 1),
                    (cols.as_ptr(), op as isize, 1),
                    false,
                )
            }
        })
    });
    y
}

/// The input gradient: `dx [batch, c_in, h, w]` from the weights and `dy`.
pub fn input_grad(g: &ConvGeometry, weight: &[f32], dy: &[f32]) -> Vec<f32> {
    let mut dx = vec![0.0; g.lengths().0];
    check_lengths(g, dx.len(), weight.len(), dy.len());
    let (rows, op, ip) = (g.col_rows(), g.out_pixels(), g.in_pixels());
    dx.par_chunks_mut(g.c_in * ip).zip(dy.par_chunks(g.c_out * op)).for_each(|(image, grad)| {
        with_scratch(g, |phases, cols| {
            let direct = g.cols_are_input();
            let dst = if direct { image.as_mut_ptr() } else { cols.as_mut_ptr() };
            // SAFETY: dst is rows x op (the image itself when it is its own
            // patch matrix), W^T rows x c_out read from c_out x rows, dy c_out x op.
            unsafe {
                matmul(
                    (rows, op, g.c_out),
                    (dst, op as isize, 1),
                    (weight.as_ptr(), 1, rows as isize),
                    (grad.as_ptr(), op as isize, 1),
                    false,
                )
            }
            if direct {
                return;
            }
            if g.stride == 1 {
                col2im(g, cols, image); // dx starts at zero
            } else {
                phases.fill(0.0);
                col2im(g, cols, phases);
                merge_phases(g, phases, image);
            }
        })
    });
    dx
}

/// Images per chunk of the weight gradient: chunks run in parallel, each
/// sums its images' products, and the chunks are added in order.
const WEIGHT_GRAD_CHUNK: usize = 4;

/// The weight gradient: `dW [c_out, c_in, k, k]` from `x` and `dy`.
pub fn weight_grad(g: &ConvGeometry, x: &[f32], dy: &[f32]) -> Vec<f32> {
    let (lx, lw, _) = g.lengths();
    check_lengths(g, x.len(), lw, dy.len());
    let (rows, op, ip) = (g.col_rows(), g.out_pixels(), g.in_pixels());
    let partials: Vec<Vec<f32>> = x
        .par_chunks(WEIGHT_GRAD_CHUNK * g.c_in * ip)
        .zip(dy.par_chunks(WEIGHT_GRAD_CHUNK * g.c_out * op))
        .map(|(images, grads)| {
            let mut dw = vec![0.0; lw];
            for (i, (image, grad)) in images.chunks(g.c_in * ip).zip(grads.chunks(g.c_out * op)).enumerate() {
                with_scratch(g, |phases, cols| {
                    let cols = patches(g, image, phases, cols);
                    // SAFETY: dw is c_out x rows, dy c_out x op, cols^T op x rows
                    // read from rows x op.
                    unsafe {
                        matmul(
                            (g.c_out, rows, op),
                            (dw.as_mut_ptr(), rows as isize, 1),
                            (grad.as_ptr(), op as isize, 1),
                            (cols.as_ptr(), 1, op as isize),
                            i > 0,
                        )
                    }
                })
            }
            dw
        })
        .collect();
    debug_assert_eq!(partials.len(), lx.div_ceil((WEIGHT_GRAD_CHUNK * g.c_in * ip).max(1)));
    let mut parts = partials.into_iter();
    let mut dw = parts.next().unwrap_or_else(|| vec![0.0; lw]);
    for part in parts {
        for (d, p) in dw.iter_mut().zip(part) {
            *d += p;
        }
    }
    dw
}

/// The slow references, from the definition
/// `y[n, co, oy, ox] = sum over ci, ky, kx of w[co, ci, ky, kx] * x[n, ci, oy*s + ky - p, ox*s + kx - p]`
/// (zero outside the image), and its two gradients.
pub mod reference {
    use super::ConvGeometry;
    use alloc::vec;
    use alloc::vec::Vec;

    /// Every (output index, input index, weight index) the sum visits.
    fn taps(g: &ConvGeometry, mut visit: impl FnMut(usize, usize, usize)) {
        let (oh, ow, k) = (g.out_height(), g.out_width(), g.kernel);
        for n in 0..g.batch {
            for co in 0..g.c_out {
                for oy in 0..oh {
                    for ox in 0..ow {
                        let yi = ((n * g.c_out + co) * oh + oy) * ow + ox;
                        for ci in 0..g.c_in {
                            for ky in 0..k {
                                for kx in 0..k {
                                    let iy = (oy * g.stride + ky) as isize - g.padding as isize;
                                    let ix = (ox * g.stride + kx) as isize - g.padding as isize;
                                    if iy < 0 || ix < 0 || iy >= g.height as isize || ix >= g.width as isize {
                                        continue;
                                    }
                                    let xi = ((n * g.c_in + ci) * g.height + iy as usize) * g.width + ix as usize;
                                    let wi = ((co * g.c_in + ci) * k + ky) * k + kx;
                                    visit(yi, xi, wi);
                                }
                            }
                        }
                    }
                }
            }
        }
    }

    pub fn forward(g: &ConvGeometry, x: &[f32], w: &[f32]) -> Vec<f32> {
        let mut y = vec![0.0; g.lengths().2];
        taps(g, |yi, xi, wi| y[yi] += w[wi] * x[xi]);
        y
    }

    pub fn input_grad(g: &ConvGeometry, w: &[f32], dy: &[f32]) -> Vec<f32> {
        let mut dx = vec![0.0; g.lengths().0];
        taps(g, |yi, xi, wi| dx[xi] += w[wi] * dy[yi]);
        dx
    }

    pub fn weight_grad(g: &ConvGeometry, x: &[f32], dy: &[f32]) -> Vec<f32> {
        let mut dw = vec![0.0; g.lengths().1];
        taps(g, |yi, xi, wi| dw[wi] += x[xi] * dy[yi]);
        dw
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::train_kernels::test_values::{assert_close, uniform};

    /// Every shape of the network (scaled down) and the edges: odd sides,
    /// a kernel wider than the padding, stride 3, one image, 1x1 at stride 1;
    /// one after the other, so each finds the buffers the last one left.
    #[test]
    fn fast_products_match_the_references() {
        let shapes = [
            // batch, c_in, h, w, c_out, k, stride, pad
            (5, 3, 16, 16, 4, 3, 2, 1), // the stem
            (5, 4, 8, 8, 6, 3, 2, 1),   // a block's first conv
            (5, 6, 4, 4, 6, 3, 1, 1),   // a block's second conv
            (5, 4, 8, 8, 6, 1, 2, 0),   // a strided shortcut
            (2, 5, 7, 9, 3, 1, 1, 0),   // 1x1, stride 1: the image is its own patch matrix
            (1, 2, 9, 7, 3, 3, 3, 1),   // stride 3, odd sides
            (2, 3, 9, 7, 4, 3, 2, 1),   // stride 2, odd sides: a phase one wider than the other
            (2, 3, 7, 9, 2, 1, 2, 0),   // a strided shortcut, odd sides
            (3, 2, 6, 5, 2, 5, 1, 1),   // kernel wider than twice the padding
            (9, 1, 3, 3, 1, 3, 1, 1),   // more images than a weight-gradient chunk
        ];
        for (i, &(batch, c_in, height, width, c_out, kernel, stride, padding)) in shapes.iter().enumerate() {
            let g = ConvGeometry { batch, c_in, height, width, c_out, kernel, stride, padding };
            let (lx, lw, ly) = g.lengths();
            let (x, w, dy) = (
                uniform(lx, 3 * i as u32, 1.0, 0.0),
                uniform(lw, 3 * i as u32 + 1, 1.0, 0.0),
                uniform(ly, 3 * i as u32 + 2, 1.0, 0.0),
            );
            assert_close(&forward(&g, &x, &w), &reference::forward(&g, &x, &w), &alloc::format!("{g:?} forward"));
            assert_close(
                &input_grad(&g, &w, &dy),
                &reference::input_grad(&g, &w, &dy),
                &alloc::format!("{g:?} input grad"),
            );
            assert_close(
                &weight_grad(&g, &x, &dy),
                &reference::weight_grad(&g, &x, &dy),
                &alloc::format!("{g:?} weight grad"),
            );
        }
    }

    #[test]
    fn products_do_not_depend_on_the_thread_count() {
        let g = ConvGeometry { batch: 11, c_in: 3, height: 12, width: 12, c_out: 5, kernel: 3, stride: 2, padding: 1 };
        let (lx, lw, ly) = g.lengths();
        let (x, w, dy) = (uniform(lx, 7, 1.0, 0.0), uniform(lw, 8, 1.0, 0.0), uniform(ly, 9, 1.0, 0.0));
        let run = || (forward(&g, &x, &w), input_grad(&g, &w, &dy), weight_grad(&g, &x, &dy));
        let one = rayon::ThreadPoolBuilder::new().num_threads(1).build().unwrap().install(run);
        let three = rayon::ThreadPoolBuilder::new().num_threads(3).build().unwrap().install(run);
        assert!(one == three, "the products changed with the thread count");
    }
}
