//! The counting network (encoder, projection head, Fourier term, classifier)
//! is defined once, in `handcount-net`, which the float edge image runs
//! too; training reads it from here.

pub use handcount_net::*;

#[cfg(test)]
mod tests {
    use super::*;
    use burn::prelude::*;

    #[test]
    fn the_direct_strided_1x1_path_computes_the_strided_convolution() {
        let device = Device::flex();
        let c = ConvBn::new(5, 7, 1, 2, &device);
        for side in [8, 9] {
            let x = Tensor::<4>::random([2, 5, side, side], burn::tensor::Distribution::Normal(0.0, 1.0), &device);
            let direct = c.conv_forward(x.clone());
            let reference = c.conv.forward(x);
            assert_eq!(direct.dims(), reference.dims());
            let diff = (direct - reference).abs().max().into_scalar::<f32>();
            assert!(diff < 1e-5, "largest difference {diff}");
        }
    }
}
