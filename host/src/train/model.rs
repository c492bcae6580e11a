//! The counting network (encoder, projection head, Fourier term, classifier)
//! is defined once, in `handcount-net`, which the float edge image runs
//! too; training reads it from here.

pub use handcount_net::*;

/// Model files: the weights and, in their metadata, the network settings
/// (under [`NET_CONFIG_KEY`]), written and read beside the key in
/// `handcount-net`.
pub use handcount_net::model_file::{ModelFileError, load_as, save, saved_config};

#[cfg(test)]
mod tests {
    use super::*;
    use burn::config::Config;
    use burn::module::Module;
    use burn::prelude::*;

    #[test]
    fn a_saved_model_describes_itself() {
        let device = Device::flex();
        let config = NetConfig::new(4).with_widths([16, 24, 48, 96]).with_fourier_weight(0.25).with_hidden(32);
        let model = config.init(&device);
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("model.bpk");
        save(&model, &path).unwrap();
        let read = saved_config(&path).unwrap().expect("metadata");
        assert_eq!(read.to_string(), config.to_string());
        let loaded = load_as(&path, &read, &device).unwrap();
        let x = Tensor::<4>::random([2, 3, 32, 32], burn::tensor::Distribution::Normal(0.0, 1.0), &device);
        let (a, b) = (model.valid().forward(x.clone()), loaded.valid().forward(x));
        assert_eq!(a.into_data(), b.into_data());
        // The weights refuse a model of another shape.
        assert!(load_as(&path, &NetConfig::new(4), &device).is_err());
    }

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

    #[test]
    fn each_pooling_gives_the_head_what_it_says() {
        let device = Device::flex();
        // Per view: output c * 4 + tile is the mean of that tile of channel c.
        let config = NetConfig::new(3).with_widths([4, 4, 4, 2]).with_pool_grid(Some(2));
        let encoder = Encoder::new(&config, &device);
        let mut values = vec![0.0f32; 2 * 8 * 8];
        for (i, v) in values.iter_mut().enumerate() {
            let (c, y, x) = (i / 64, (i % 64) / 8, i % 8);
            *v = (10 * c + 2 * (y / 4) + x / 4) as f32;
        }
        let map = Tensor::<4>::from_data(TensorData::new(values, [1, 2, 8, 8]), &device);
        let pooled: Vec<f32> = encoder.pool(map).into_data().try_to_vec().unwrap();
        assert_eq!(pooled, [0.0, 1.0, 2.0, 3.0, 10.0, 11.0, 12.0, 13.0]);
        assert_eq!(config.pooled_features(), 8);
        // Spatial: every cell of the narrowed map, for a model that runs.
        let config = NetConfig::new(3).with_widths([4, 4, 4, 6]).with_spatial_channels(Some(2)).with_view_size(32);
        assert_eq!((config.map_side(), config.pooled_features()), (4, 2 * 4 * 4));
        let model = config.init(&device);
        let x = Tensor::<4>::random([2, 3, 64, 64], burn::tensor::Distribution::Normal(0.0, 1.0), &device);
        assert_eq!(model.embedder.encoder.forward(x.clone()).dims(), [2, 32]);
        assert_eq!(model.valid().forward(x.clone()).dims(), [2, 3]);
        // A model file written before these settings reads as the global pool.
        let old =
            r#"{"classes":6,"view_size":64,"widths":[16,24,48,64],"hidden":64,"fourier_weight":0.5,"dropout":0.2}"#;
        let read = NetConfig::load_binary(old.as_bytes()).unwrap();
        assert_eq!((read.grid(), read.spatial(), read.attention(), read.pooled_features()), (1, 0, 0, 64));
        // Attention: the cells attended and averaged, one value per channel.
        let config =
            crate::train::Pooling::Attention.apply(NetConfig::new(3).with_widths([4, 4, 4, 8]).with_view_size(32));
        assert_eq!(crate::train::Pooling::of(&config), Some(crate::train::Pooling::Attention));
        assert_eq!((config.attention(), config.pooled_features()), (1, 8));
        let model = config.init(&device);
        assert_eq!(model.embedder.encoder.attention.as_ref().unwrap().position.val().dims(), [1, 16, 8]);
        assert_eq!(model.embedder.encoder.forward(x.clone()).dims(), [2, 8]);
        assert_eq!(model.valid().forward(x).dims(), [2, 3]);
    }
}
