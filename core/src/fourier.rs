//! The Fourier feature term and the f32 stage between the projection head and
//! the classifier, steps 1-6 of the contract in [`crate::quant`].

/// Length of the projection (the FFT size).
pub const N: usize = 128;

/// Step 2: divide by the L2 norm (summed upwards), floored at 1e-12.
fn normalize(v: &mut [f32; N]) {
    let mut ss = 0.0f32;
    for &x in v.iter() {
        ss += x * x;
    }
    let norm = libm::sqrtf(ss).max(1e-12);
    for x in v.iter_mut() {
        *x /= norm;
    }
}

/// Steps 3-4: `F(z)`, the DFT magnitude over all 128 bins over `sqrt(128)`.
pub fn fourier_term(z: &[f32; N]) -> [f32; N] {
    let mut buf = *z;
    let x = microfft::real::rfft_128(&mut buf);
    let mut f = [0.0f32; N];
    f[0] = libm::fabsf(x[0].re);
    f[N / 2] = libm::fabsf(x[0].im);
    for k in 1..N / 2 {
        let m = libm::sqrtf(x[k].re * x[k].re + x[k].im * x[k].im);
        f[k] = m;
        f[N - k] = m;
    }
    let root_n = 11.313708f32;
    for v in f.iter_mut() {
        *v /= root_n;
    }
    f
}

/// Steps 1-6: from the projection head's int8 output (`scale`, `zero_point`)
/// to the classifier's int8 input at scale `out_scale`. Never inlined: its
/// f32 buffers are on the stack only while it runs, not beside a
/// convolution's in the executor's frame.
#[inline(never)]
pub fn classifier_input(q: &[i8; N], scale: f32, zero_point: i32, fourier_weight: f32, out_scale: f32) -> [i8; N] {
    let mut z = [0.0f32; N];
    for (v, &q) in z.iter_mut().zip(q) {
        *v = (q as i32 - zero_point) as f32 * scale;
    }
    normalize(&mut z);
    let f = fourier_term(&z);
    let mut u = [0.0f32; N];
    for i in 0..N {
        u[i] = z[i] + fourier_weight * f[i];
    }
    normalize(&mut u);
    let mut out = [0i8; N];
    for (o, &v) in out.iter_mut().zip(&u) {
        *o = libm::roundf(v / out_scale).clamp(-127.0, 127.0) as i8;
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_impulse_has_a_flat_spectrum_and_a_constant_only_dc() {
        let mut z = [0.0f32; N];
        z[5] = 1.0;
        let f = fourier_term(&z);
        assert!(f.iter().all(|&v| (v - 1.0 / 11.313708).abs() < 1e-6), "{f:?}");
        let c = [1.0f32 / 11.313708; N];
        let f = fourier_term(&c);
        assert!((f[0] - 1.0).abs() < 1e-5 && f[1..].iter().all(|&v| v.abs() < 1e-5));
    }

    #[test]
    fn the_term_keeps_the_norm_mirrors_and_ignores_circular_shifts() {
        let mut z = [0.0f32; N];
        for (i, v) in z.iter_mut().enumerate() {
            *v = libm::sinf(i as f32 * 0.37) + 0.1 * (i % 5) as f32;
        }
        let f = fourier_term(&z);
        let norm = |v: &[f32; N]| libm::sqrtf(v.iter().map(|x| x * x).sum::<f32>());
        assert!((norm(&f) - norm(&z)).abs() < 1e-3 * norm(&z), "Parseval");
        for k in 1..N / 2 {
            assert_eq!(f[k], f[N - k]);
        }
        let mut shifted = [0.0f32; N];
        for i in 0..N {
            shifted[(i + 9) % N] = z[i];
        }
        let g = fourier_term(&shifted);
        assert!(f.iter().zip(&g).all(|(a, b)| (a - b).abs() < 1e-4));
    }

    #[test]
    fn the_classifier_input_is_unit_length_at_its_scale() {
        let mut q = [0i8; N];
        for (i, v) in q.iter_mut().enumerate() {
            *v = ((i * 37) % 255) as i32 as i8;
        }
        let out = classifier_input(&q, 0.02, 3, 0.5, 1.0 / 127.0);
        let len = libm::sqrtf(out.iter().map(|&v| (v as f32 / 127.0).powi(2)).sum::<f32>());
        assert!((len - 1.0).abs() < 0.02, "{len}");
        // All-zero projection: no division by zero, all zeros out.
        assert_eq!(classifier_input(&[3; N], 0.02, 3, 0.5, 1.0 / 127.0), [0; N]);
    }
}
