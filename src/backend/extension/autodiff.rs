//! The backward passes of [`KernelOps`] on an autodiff device: each operation records its
//! inputs and computes its gradients with the inner backend's [`KernelOps`], so flex's
//! gradients run on the kernels too.

use burn::backend::autodiff::NodeId;
use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::checkpoint::strategy::CheckpointStrategy;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops, OpsKind};
use burn::backend::ops::{ConvOptions, ModuleOps};
use burn::backend::tensor::FloatTensor;
use burn::backend::{Autodiff, AutodiffBackend};

use super::{KernelOps, Residual, conv2d_batch_norm_in_steps};

/// The backward step of [`KernelOps::conv2d_unbiased`] on an autodiff device.
#[derive(Debug)]
struct UnbiasedConvBackward;

impl<B: KernelOps> Backward<B, 2> for UnbiasedConvBackward {
    type State = (NodeId, NodeId, ConvOptions<2>);

    fn backward(
        self,
        ops: Ops<Self::State, 2>,
        grads: &mut Gradients,
        checkpointer: &mut Checkpointer,
    ) {
        let [node_x, node_weight] = ops.parents;
        let dy = grads.consume::<B>(&ops.node);
        let (x_state, weight_state, options) = ops.state;
        let x = checkpointer.retrieve_node_output::<FloatTensor<B>>(x_state);
        let weight = checkpointer.retrieve_node_output::<FloatTensor<B>>(weight_state);
        if let Some(node) = node_x {
            let dx =
                B::conv2d_unbiased_x_grad(x.clone(), weight.clone(), dy.clone(), options.clone());
            grads.register::<B>(node.id, dx);
        }
        if let Some(node) = node_weight {
            grads.register::<B>(
                node.id,
                B::conv2d_unbiased_weight_grad(x, weight, dy, options),
            );
        }
    }
}

/// The backward step of [`KernelOps::batch_norm_batch`]: the batch statistics come along as the
/// forward computed them.
#[derive(Debug)]
struct BatchNormBackward;

impl<B: KernelOps> Backward<B, 3> for BatchNormBackward {
    type State = (NodeId, NodeId, FloatTensor<B>, FloatTensor<B>, f64);

    fn backward(
        self,
        ops: Ops<Self::State, 3>,
        grads: &mut Gradients,
        checkpointer: &mut Checkpointer,
    ) {
        let [node_x, node_gamma, node_beta] = ops.parents;
        let dy = grads.consume::<B>(&ops.node);
        let (x_state, gamma_state, mean, variance, epsilon) = ops.state;
        let x = checkpointer.retrieve_node_output::<FloatTensor<B>>(x_state);
        let gamma = checkpointer.retrieve_node_output::<FloatTensor<B>>(gamma_state);
        let (dx, dgamma, dbeta) = B::batch_norm_batch_grads(x, gamma, mean, variance, epsilon, dy);
        for (node, grad) in [(node_x, dx), (node_gamma, dgamma), (node_beta, dbeta)] {
            if let Some(node) = node {
                grads.register::<B>(node.id, grad);
            }
        }
    }
}

/// The backward step of [`KernelOps::max_pool2d_plain`]: the winners are found again from the
/// input.
#[derive(Debug)]
struct MaxPoolBackward;

impl<B: KernelOps> Backward<B, 1> for MaxPoolBackward {
    type State = (NodeId, [[usize; 2]; 3]);

    fn backward(
        self,
        ops: Ops<Self::State, 1>,
        grads: &mut Gradients,
        checkpointer: &mut Checkpointer,
    ) {
        let [node_x] = ops.parents;
        let dy = grads.consume::<B>(&ops.node);
        let (x_state, [kernel, stride, padding]) = ops.state;
        let x = checkpointer.retrieve_node_output::<FloatTensor<B>>(x_state);
        if let Some(node) = node_x {
            grads.register::<B>(
                node.id,
                B::max_pool2d_plain_grad(x, dy, kernel, stride, padding),
            );
        }
    }
}

impl<B: KernelOps, C: CheckpointStrategy> KernelOps for Autodiff<B, C> {
    fn max_pool2d_plain(
        x: FloatTensor<Self>,
        kernel: [usize; 2],
        stride: [usize; 2],
        padding: [usize; 2],
    ) -> FloatTensor<Self> {
        match MaxPoolBackward
            .prepare::<C>([x.node()])
            .compute_bound()
            .stateful()
        {
            OpsKind::Tracked(mut prep) => {
                let state = (prep.checkpoint(&x), [kernel, stride, padding]);
                prep.finish(
                    state,
                    B::max_pool2d_plain(x.into_primitive(), kernel, stride, padding),
                )
            }
            OpsKind::UnTracked(prep) => prep.finish(B::max_pool2d_plain(
                x.into_primitive(),
                kernel,
                stride,
                padding,
            )),
        }
    }

    fn conv2d_unbiased(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        options: ConvOptions<2>,
    ) -> FloatTensor<Self> {
        let prep = UnbiasedConvBackward
            .prepare::<C>([x.node(), weight.node()])
            .compute_bound()
            .stateful();
        match prep {
            OpsKind::Tracked(mut prep) => {
                let state = (
                    prep.checkpoint(&x),
                    prep.checkpoint(&weight),
                    options.clone(),
                );
                let y = B::conv2d_unbiased(x.into_primitive(), weight.into_primitive(), options);
                prep.finish(state, y)
            }
            OpsKind::UnTracked(prep) => prep.finish(B::conv2d_unbiased(
                x.into_primitive(),
                weight.into_primitive(),
                options,
            )),
        }
    }

    fn conv2d_batch_norm(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        options: ConvOptions<2>,
        gamma: FloatTensor<Self>,
        beta: FloatTensor<Self>,
        mean: FloatTensor<Self>,
        variance: FloatTensor<Self>,
        epsilon: f64,
        residual: Residual<Self>,
        relu: bool,
    ) -> FloatTensor<Self> {
        let residual = residual.into_option();
        // Where a gradient must flow, the steps record it one by one.
        let tracked = [&x, &weight, &gamma, &beta].into_iter().chain(&residual);
        if tracked.into_iter().any(|t| t.is_tracked()) {
            return conv2d_batch_norm_in_steps::<Self>(
                x, weight, options, gamma, beta, mean, variance, epsilon, residual, relu,
            );
        }
        let [x, weight, gamma, beta, mean, variance] =
            [x, weight, gamma, beta, mean, variance].map(|t| t.into_primitive());
        let residual = Residual::from(residual.map(|r| r.into_primitive()));
        Self::from_inner(B::conv2d_batch_norm(
            x, weight, options, gamma, beta, mean, variance, epsilon, residual, relu,
        ))
    }

    fn batch_norm_given(
        x: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        beta: FloatTensor<Self>,
        mean: FloatTensor<Self>,
        variance: FloatTensor<Self>,
        epsilon: f64,
    ) -> FloatTensor<Self> {
        // Where a gradient must flow, burn's composite form records it.
        if [&x, &gamma, &beta].iter().any(|t| t.is_tracked()) {
            return Self::batch_norm(x, gamma, beta, mean, variance, epsilon);
        }
        let [x, gamma, beta, mean, variance] =
            [x, gamma, beta, mean, variance].map(|t| t.into_primitive());
        Self::from_inner(B::batch_norm_given(x, gamma, beta, mean, variance, epsilon))
    }

    fn batch_norm_batch(
        x: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        beta: FloatTensor<Self>,
        epsilon: f64,
    ) -> (FloatTensor<Self>, FloatTensor<Self>, FloatTensor<Self>) {
        let prep = BatchNormBackward
            .prepare::<C>([x.node(), gamma.node(), beta.node()])
            .compute_bound()
            .stateful();
        match prep {
            OpsKind::Tracked(mut prep) => {
                let (x_state, gamma_state) = (prep.checkpoint(&x), prep.checkpoint(&gamma));
                let (y, mean, variance) = B::batch_norm_batch(
                    x.into_primitive(),
                    gamma.into_primitive(),
                    beta.into_primitive(),
                    epsilon,
                );
                let state = (
                    x_state,
                    gamma_state,
                    mean.clone(),
                    variance.clone(),
                    epsilon,
                );
                let y = prep.finish(state, y);
                (y, Self::from_inner(mean), Self::from_inner(variance))
            }
            OpsKind::UnTracked(prep) => {
                let (y, mean, variance) = B::batch_norm_batch(
                    x.into_primitive(),
                    gamma.into_primitive(),
                    beta.into_primitive(),
                    epsilon,
                );
                (
                    prep.finish(y),
                    Self::from_inner(mean),
                    Self::from_inner(variance),
                )
            }
        }
    }
}
