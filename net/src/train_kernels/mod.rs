//! The encoder's convolutions and batch norms as Burn operations of our own
//! for training on the CPU (a backend extension), with hand-written backward
//! passes.
//!
//! Why: on the flex backend a convolution's backward pass went through
//! Burn's generic fallbacks (a transposed convolution for the input gradient,
//! unfold and matrix products for the weight gradient) and took twice its
//! forward pass, and training batch norm through a dozen tensor operations
//! (swapped dims, reshapes, means); the convolutions were 85 % of a training
//! step, the 3-channel stem alone a quarter at 1.2 GMAC/s
//! (docs/lab/throughput.md). Here each convolution product is im2col plus one matrix
//! product per image ([`conv`]) and batch norm two passes each way
//! ([`batch_norm`]), each beside a slow reference that the tests hold it to.
//!
//! The operations are [`TrainKernels`]' methods: on flex they run [`conv`]
//! and [`batch_norm`]; on ndarray (the `ndarray` feature) their default
//! bodies are Burn's own; under autodiff they record our gradients as their
//! backward steps. [`conv2d`] and [`batch_norm_train`] call them on tensors,
//! and [`crate::ConvBn`] takes them while [`OWN_KERNELS`] is set.

pub mod batch_norm;
pub mod conv;

use burn::backend::autodiff::NodeId;
use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::checkpoint::strategy::CheckpointStrategy;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops, OpsKind};
use burn::backend::ops::{ConvOptions, ModuleOps};
use burn::backend::tensor::FloatTensor;
use burn::backend::{Autodiff, AutodiffBackend, Backend, Dispatch, Flex, TensorMetadata, backend_extension};
use burn::tensor::{DType, Tensor, TensorData};
use conv::ConvGeometry;

/// Whether [`crate::ConvBn`] takes [`conv2d`] (the default) or Burn's own
/// convolution (the profile compares both in one run).
pub static OWN_KERNELS: core::sync::atomic::AtomicBool = core::sync::atomic::AtomicBool::new(true);

fn options(stride: usize, padding: usize) -> ConvOptions<2> {
    ConvOptions::new([stride, stride], [padding, padding], [1, 1], 1)
}

/// The training operations whose backward passes are ours.
#[backend_extension(Flex, NdArray: cfg(feature = "ndarray"), Autodiff)]
pub trait TrainKernels: Backend {
    /// A square convolution without bias, groups or dilation. Input
    /// `[batch, c_in, h, w]`, weight `[c_out, c_in, k, k]`.
    fn train_conv2d(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        stride: usize,
        padding: usize,
    ) -> FloatTensor<Self> {
        Self::conv2d(x, weight, None, options(stride, padding))
    }

    /// The gradient of the input, given the output's.
    fn train_conv2d_input_grad(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        grad: FloatTensor<Self>,
        stride: usize,
        padding: usize,
    ) -> FloatTensor<Self> {
        Self::conv2d_x_backward(x, weight, grad, options(stride, padding))
    }

    /// The gradient of the weights, given the output's.
    fn train_conv2d_weight_grad(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        grad: FloatTensor<Self>,
        stride: usize,
        padding: usize,
    ) -> FloatTensor<Self> {
        Self::conv2d_weight_backward(x, weight, grad, options(stride, padding))
    }

    /// Batch norm with the batch's statistics, over dim 1 of a 4-d input:
    /// `(output, mean, variance)`, the variance biased.
    fn train_batch_norm(
        x: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        beta: FloatTensor<Self>,
        epsilon: f64,
    ) -> (FloatTensor<Self>, FloatTensor<Self>, FloatTensor<Self>) {
        let r = Self::batch_norm_train(x, gamma, beta, epsilon);
        (r.output, r.mean, r.variance)
    }

    /// The gradients of the input, gamma and beta, given the output's.
    fn train_batch_norm_grads(
        x: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        mean: FloatTensor<Self>,
        variance: FloatTensor<Self>,
        epsilon: f64,
        grad: FloatTensor<Self>,
    ) -> (FloatTensor<Self>, FloatTensor<Self>, FloatTensor<Self>) {
        let r = Self::batch_norm_train_backward(x, gamma, mean, variance, epsilon, grad);
        (r.x_grad, r.gamma_grad, r.beta_grad)
    }
}

#[cfg(feature = "ndarray")]
impl TrainKernels for burn::backend::NdArray {}

/// The geometry of `x` convolved with `weight`, or `None` where the kernels
/// do not apply (not f32, not square).
fn geometry(x: &FloatTensor<Flex>, weight: &FloatTensor<Flex>, stride: usize, padding: usize) -> Option<ConvGeometry> {
    let (xs, ws) = (x.shape(), weight.shape());
    let f32s = x.dtype() == DType::F32 && weight.dtype() == DType::F32;
    if !f32s || xs.num_dims() != 4 || ws.num_dims() != 4 || ws[2] != ws[3] || ws[1] != xs[1] {
        return None;
    }
    Some(ConvGeometry {
        batch: xs[0],
        c_in: xs[1],
        height: xs[2],
        width: xs[3],
        c_out: ws[0],
        kernel: ws[2],
        stride,
        padding,
    })
}

fn values(t: &FloatTensor<Flex>) -> burn::backend::flex::FlexTensor {
    t.to_contiguous()
}

fn tensor<const D: usize>(values: alloc::vec::Vec<f32>, shape: [usize; D]) -> FloatTensor<Flex> {
    burn::backend::flex::FlexTensor::from_data(TensorData::new(values, shape))
}

fn slice(t: &burn::backend::flex::FlexTensor) -> &[f32] {
    t.as_slice::<f32>().expect("a contiguous f32 tensor")
}

impl TrainKernels for Flex {
    fn train_conv2d(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        stride: usize,
        padding: usize,
    ) -> FloatTensor<Self> {
        let Some(g) = geometry(&x, &weight, stride, padding) else {
            return Self::conv2d(x, weight, None, options(stride, padding));
        };
        let (x, weight) = (values(&x), values(&weight));
        let y = conv::forward(&g, slice(&x), slice(&weight));
        tensor(y, [g.batch, g.c_out, g.out_height(), g.out_width()])
    }

    fn train_conv2d_input_grad(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        grad: FloatTensor<Self>,
        stride: usize,
        padding: usize,
    ) -> FloatTensor<Self> {
        let Some(g) = geometry(&x, &weight, stride, padding) else {
            return Self::conv2d_x_backward(x, weight, grad, options(stride, padding));
        };
        let (weight, grad) = (values(&weight), values(&grad));
        let dx = conv::input_grad(&g, slice(&weight), slice(&grad));
        tensor(dx, [g.batch, g.c_in, g.height, g.width])
    }

    fn train_conv2d_weight_grad(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        grad: FloatTensor<Self>,
        stride: usize,
        padding: usize,
    ) -> FloatTensor<Self> {
        let Some(g) = geometry(&x, &weight, stride, padding) else {
            return Self::conv2d_weight_backward(x, weight, grad, options(stride, padding));
        };
        let (x, grad) = (values(&x), values(&grad));
        let dw = conv::weight_grad(&g, slice(&x), slice(&grad));
        tensor(dw, [g.c_out, g.c_in, g.kernel, g.kernel])
    }

    fn train_batch_norm(
        x: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        beta: FloatTensor<Self>,
        epsilon: f64,
    ) -> (FloatTensor<Self>, FloatTensor<Self>, FloatTensor<Self>) {
        let Some(shape) = norm_shape(&x, &[&gamma, &beta]) else {
            let r = Self::batch_norm_train(x, gamma, beta, epsilon);
            return (r.output, r.mean, r.variance);
        };
        let dims: [usize; 4] = x.shape().dims();
        let (x, gamma, beta) = (values(&x), values(&gamma), values(&beta));
        let r = batch_norm::forward(&shape, slice(&x), slice(&gamma), slice(&beta), epsilon);
        (tensor(r.output, dims), tensor(r.mean, [shape.channels]), tensor(r.variance, [shape.channels]))
    }

    fn train_batch_norm_grads(
        x: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        mean: FloatTensor<Self>,
        variance: FloatTensor<Self>,
        epsilon: f64,
        grad: FloatTensor<Self>,
    ) -> (FloatTensor<Self>, FloatTensor<Self>, FloatTensor<Self>) {
        let Some(shape) = norm_shape(&x, &[&gamma, &mean, &variance, &grad]) else {
            let r = Self::batch_norm_train_backward(x, gamma, mean, variance, epsilon, grad);
            return (r.x_grad, r.gamma_grad, r.beta_grad);
        };
        let dims: [usize; 4] = x.shape().dims();
        let [x, gamma, mean, variance, grad] = [&x, &gamma, &mean, &variance, &grad].map(values);
        let (dx, dgamma, dbeta) = batch_norm::backward(
            &shape,
            slice(&x),
            slice(&gamma),
            slice(&mean),
            slice(&variance),
            epsilon,
            slice(&grad),
        );
        (tensor(dx, dims), tensor(dgamma, [shape.channels]), tensor(dbeta, [shape.channels]))
    }
}

/// The shape of a 4-d f32 batch-norm input, or `None` where the kernels do
/// not apply; `others` must be f32 too.
fn norm_shape(x: &FloatTensor<Flex>, others: &[&FloatTensor<Flex>]) -> Option<batch_norm::NormShape> {
    let s = x.shape();
    let f32s = core::iter::once(x).chain(others.iter().copied()).all(|t| t.dtype() == DType::F32);
    (f32s && s.num_dims() == 4).then(|| batch_norm::NormShape { batch: s[0], channels: s[1], pixels: s[2] * s[3] })
}

impl<B: TrainKernels, C: CheckpointStrategy> TrainKernels for Autodiff<B, C> {
    fn train_conv2d(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        stride: usize,
        padding: usize,
    ) -> FloatTensor<Self> {
        /// The backward step: the input and weight gradients from the
        /// checkpointed input and weights, only for those that need one.
        #[derive(Debug)]
        struct TrainConvBackward;

        impl<B: TrainKernels> Backward<B, 2> for TrainConvBackward {
            type State = (NodeId, NodeId, usize, usize);

            fn backward(self, ops: Ops<Self::State, 2>, grads: &mut Gradients, checkpointer: &mut Checkpointer) {
                let [node_x, node_weight] = ops.parents;
                let grad = grads.consume::<B>(&ops.node);
                let (x_state, weight_state, stride, padding) = ops.state;
                let x = checkpointer.retrieve_node_output::<B::FloatTensorPrimitive>(x_state);
                let weight = checkpointer.retrieve_node_output::<B::FloatTensorPrimitive>(weight_state);
                if let Some(node) = node_x {
                    let dx = B::train_conv2d_input_grad(x.clone(), weight.clone(), grad.clone(), stride, padding);
                    grads.register::<B>(node.id, dx);
                }
                if let Some(node) = node_weight {
                    grads.register::<B>(node.id, B::train_conv2d_weight_grad(x, weight, grad, stride, padding));
                }
            }
        }

        match TrainConvBackward.prepare::<C>([x.node(), weight.node()]).compute_bound().stateful() {
            OpsKind::Tracked(mut prep) => {
                let x_state = prep.checkpoint(&x);
                let weight_state = prep.checkpoint(&weight);
                let y = B::train_conv2d(x.into_primitive(), weight.into_primitive(), stride, padding);
                prep.finish((x_state, weight_state, stride, padding), y)
            }
            OpsKind::UnTracked(prep) => {
                prep.finish(B::train_conv2d(x.into_primitive(), weight.into_primitive(), stride, padding))
            }
        }
    }

    fn train_batch_norm(
        x: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        beta: FloatTensor<Self>,
        epsilon: f64,
    ) -> (FloatTensor<Self>, FloatTensor<Self>, FloatTensor<Self>) {
        /// The backward step, from the checkpointed input and gamma and the
        /// statistics the forward pass computed.
        #[derive(Debug)]
        struct TrainBatchNormBackward;

        impl<B: TrainKernels> Backward<B, 3> for TrainBatchNormBackward {
            type State = (NodeId, NodeId, B::FloatTensorPrimitive, B::FloatTensorPrimitive, f64);

            fn backward(self, ops: Ops<Self::State, 3>, grads: &mut Gradients, checkpointer: &mut Checkpointer) {
                let [node_x, node_gamma, node_beta] = ops.parents;
                let grad = grads.consume::<B>(&ops.node);
                let (x_state, gamma_state, mean, variance, epsilon) = ops.state;
                let x = checkpointer.retrieve_node_output::<B::FloatTensorPrimitive>(x_state);
                let gamma = checkpointer.retrieve_node_output::<B::FloatTensorPrimitive>(gamma_state);
                let (dx, dgamma, dbeta) = B::train_batch_norm_grads(x, gamma, mean, variance, epsilon, grad);
                for (node, g) in [(node_x, dx), (node_gamma, dgamma), (node_beta, dbeta)] {
                    if let Some(node) = node {
                        grads.register::<B>(node.id, g);
                    }
                }
            }
        }

        let statistics = |mean, variance| (Self::from_inner(mean), Self::from_inner(variance));
        match TrainBatchNormBackward.prepare::<C>([x.node(), gamma.node(), beta.node()]).compute_bound().stateful() {
            OpsKind::Tracked(mut prep) => {
                let x_state = prep.checkpoint(&x);
                let gamma_state = prep.checkpoint(&gamma);
                let (y, mean, variance) =
                    B::train_batch_norm(x.into_primitive(), gamma.into_primitive(), beta.into_primitive(), epsilon);
                let state = (x_state, gamma_state, mean.clone(), variance.clone(), epsilon);
                let (mean, variance) = statistics(mean, variance);
                (prep.finish(state, y), mean, variance)
            }
            OpsKind::UnTracked(prep) => {
                let (y, mean, variance) =
                    B::train_batch_norm(x.into_primitive(), gamma.into_primitive(), beta.into_primitive(), epsilon);
                let (mean, variance) = statistics(mean, variance);
                (prep.finish(y), mean, variance)
            }
        }
    }
}

/// [`TrainKernels::train_conv2d`] on tensors: `x` convolved with `weight`
/// at `stride` with `padding` on every side.
pub fn conv2d(x: Tensor<4>, weight: Tensor<4>, stride: usize, padding: usize) -> Tensor<4> {
    Tensor::from_dispatch(<Dispatch as TrainKernels>::train_conv2d(
        x.into_dispatch(),
        weight.into_dispatch(),
        stride,
        padding,
    ))
}

/// Burn's `BatchNorm::forward` in training (the batch's statistics, the
/// running ones moved towards them by the momentum), through
/// [`TrainKernels::train_batch_norm`].
pub fn batch_norm_train(bn: &burn::nn::BatchNorm, x: Tensor<4>) -> Tensor<4> {
    let device = x.device();
    let (y, mean, variance) = <Dispatch as TrainKernels>::train_batch_norm(
        x.into_dispatch(),
        bn.gamma.val().into_dispatch(),
        bn.beta.val().into_dispatch(),
        bn.epsilon,
    );
    let (mean, variance) = (Tensor::<1>::from_dispatch(mean), Tensor::<1>::from_dispatch(variance));
    let moved = |running: Tensor<1>, batch: Tensor<1>| {
        running.to_device(&device).mul_scalar(1.0 - bn.momentum).add(batch.detach().mul_scalar(bn.momentum)).detach()
    };
    bn.running_mean.update(moved(bn.running_mean.value_sync(), mean));
    bn.running_var.update(moved(bn.running_var.value_sync(), variance));
    Tensor::from_dispatch(y)
}

/// Inputs and comparisons the kernels' tests share.
#[cfg(test)]
mod test_values {
    use alloc::vec::Vec;

    /// `len` values spread over `centre +- half_width` (xorshift from `seed`).
    pub fn uniform(len: usize, seed: u32, half_width: f32, centre: f32) -> Vec<f32> {
        let mut s = seed.wrapping_mul(2_654_435_761).wrapping_add(1);
        (0..len)
            .map(|_| {
                s ^= s << 13;
                s ^= s >> 17;
                s ^= s << 5;
                ((s % 2001) as f32 / 1000.0 - 1.0) * half_width + centre
            })
            .collect()
    }

    /// The fast product against its reference, within 1e-4 relative.
    pub fn assert_close(fast: &[f32], slow: &[f32], what: &str) {
        assert_eq!(fast.len(), slow.len(), "{what}: lengths");
        for (i, (a, b)) in fast.iter().zip(slow).enumerate() {
            assert!((a - b).abs() <= 1e-4 * (1.0 + b.abs()), "{what}[{i}]: {a} against {b}");
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::{Device, Distribution};

    /// On flex under autodiff, the operation's output and both gradients
    /// are those of Burn's own convolution, at each kind of the encoder's
    /// convolutions; and with the input untracked (the stem) only the
    /// weights get one.
    #[test]
    fn gradients_match_burns_convolution() {
        let device = Device::flex().autodiff();
        for (c_in, side, c_out, k, stride) in [(3, 16, 4, 3, 2), (4, 8, 6, 3, 1), (4, 8, 6, 1, 2)] {
            let padding = k / 2;
            let x = Tensor::<4>::random([3, c_in, side, side], Distribution::Normal(0.0, 1.0), &device);
            let w = Tensor::<4>::random([c_out, c_in, k, k], Distribution::Normal(0.0, 0.3), &device);
            let probe =
                Tensor::<4>::random([3, c_out, side / stride, side / stride], Distribution::Normal(0.0, 1.0), &device);
            let run = |own: bool| {
                let (x, w) = (x.clone().require_grad(), w.clone().require_grad());
                let y = if own {
                    conv2d(x.clone(), w.clone(), stride, padding)
                } else {
                    burn::tensor::module::conv2d(x.clone(), w.clone(), None, options(stride, padding))
                };
                let grads = (y.clone() * probe.clone()).sum().backward();
                (y.into_data(), x.grad(&grads).unwrap().into_data(), w.grad(&grads).unwrap().into_data())
            };
            let (ours, burns) = (run(true), run(false));
            let tolerance = burn::tensor::Tolerance::<f32>::absolute(1e-4);
            ours.0.assert_approx_eq::<f32>(&burns.0, tolerance);
            ours.1.assert_approx_eq::<f32>(&burns.1, tolerance);
            ours.2.assert_approx_eq::<f32>(&burns.2, tolerance);

            let w_only = w.clone().require_grad();
            let grads = (conv2d(x.clone(), w_only.clone(), stride, padding) * probe).sum().backward();
            assert!(x.grad(&grads).is_none());
            w_only.grad(&grads).unwrap().into_data().assert_approx_eq::<f32>(&burns.2, tolerance);
        }
    }

    /// Training batch norm: output, the three gradients and the running
    /// statistics after two steps are those of Burn's `BatchNorm::forward`.
    #[test]
    fn batch_norm_matches_burns() {
        let device = Device::flex().autodiff();
        let x = Tensor::<4>::random([3, 5, 6, 7], Distribution::Normal(4.0, 2.0), &device);
        let probe = Tensor::<4>::random([3, 5, 6, 7], Distribution::Normal(0.0, 1.0), &device);
        let run = |own: bool| {
            // A layer of its own per run: clones share the running statistics.
            let (bn, x) = (burn::nn::BatchNormConfig::new(5).init(&device), x.clone().require_grad());
            let mut outputs = alloc::vec::Vec::new();
            for step in 0..2 {
                let input = x.clone().mul_scalar(1.0 + step as f32);
                let y = if own { batch_norm_train(&bn, input) } else { bn.forward(input) };
                let grads = (y.clone() * probe.clone()).sum().backward();
                outputs.push(y.into_data());
                outputs.push(x.grad(&grads).unwrap().into_data());
                outputs.push(bn.gamma.val().grad(&grads).unwrap().into_data());
                outputs.push(bn.beta.val().grad(&grads).unwrap().into_data());
            }
            outputs.push(bn.running_mean.value_sync().into_data());
            outputs.push(bn.running_var.value_sync().into_data());
            outputs
        };
        let tolerance = burn::tensor::Tolerance::<f32>::absolute(1e-4);
        for (ours, burns) in run(true).iter().zip(run(false)) {
            assert_eq!(ours.shape(), burns.shape());
            ours.assert_approx_eq::<f32>(&burns, tolerance);
        }
    }
}
