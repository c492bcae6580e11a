//! What a layer list computes, tensor by tensor: the host's one reading of
//! the blob's implicit wiring (`handcount_core::quant`). The folded float
//! network ([`super::float::FloatNet`]) and the int8 one
//! ([`super::net::QuantNet`]) are both flat lists of layers in the blob's
//! execution order; every pass over either (float tracing, equalization,
//! calibration, bias correction, the error budget, the layer report) walks
//! the [`Graph`] made here instead of naming layers or counting offsets.
//!
//! The rules, as the contract states them: a layer reads the tensor the
//! layer before it wrote (the first reads the network input); a shortcut
//! reads the same tensor as the layer after it (the block's input), writes
//! no tensor, and its accumulator is added into the convolution two layers
//! on, before that layer's ReLU; the projection layer writes two tensors,
//! its own output and `z'` (the f32 Fourier stage's result), which the next
//! layer reads; the last layer's tensor is the logits.

use super::net::Kind;

/// The shape of one layer, as much as the wiring needs.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct LayerShape {
    pub kind: Kind,
    pub projection: bool,
    pub k: usize,
    pub stride: usize,
    pub c_out: usize,
}

/// What a layer reads.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Source {
    /// The tiled network input.
    Input,
    /// A tensor of the [`Graph`], by index.
    Tensor(usize),
}

/// One layer's place in the data flow.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Step {
    pub reads: Source,
    /// The tensor this layer writes (none for a shortcut; for the projection,
    /// its own output, with `z'` the next).
    pub writes: Option<usize>,
    /// A convolution that closes a block: the shortcut layer whose
    /// accumulator it adds.
    pub adds: Option<usize>,
    /// A shortcut: the convolution that adds it.
    pub added_by: Option<usize>,
}

/// One tensor a forward pass writes.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct TensorInfo {
    /// `stem`, `block2.conv1`, `block2.out`, `pool`, `head1`, `projection`,
    /// `z'`, `fc1`, `logits` for the shipped network (with the spatial
    /// head, `conv14` and `flatten` where `pool` is).
    pub name: String,
    pub channels: usize,
    /// Side of the map; 1 for a vector.
    pub side: usize,
    /// The layer that writes it.
    pub layer: usize,
    /// `z'`: written by the Fourier stage after the projection layer, not by
    /// the layer's own arithmetic.
    pub z_prime: bool,
}

/// The data flow of a layer list: a [`Step`] per layer, a [`TensorInfo`] per
/// tensor in the order the forward pass writes them (the order of
/// [`super::reference::trace`] and of [`super::float::Trace`]).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Graph {
    pub layers: Vec<LayerShape>,
    pub steps: Vec<Step>,
    pub tensors: Vec<TensorInfo>,
}

impl Graph {
    /// The graph of `layers` on a tiled input of side `input_side`. A list
    /// that is not a network of the blob's kind (a shortcut with no
    /// convolution two on, no projection, a map after the pool) is wired as
    /// far as it goes; [`Graph::check`] says what is wrong with it.
    pub fn new(layers: Vec<LayerShape>, input_side: usize) -> Graph {
        let (mut steps, mut tensors) = (Vec::with_capacity(layers.len()), Vec::<TensorInfo>::new());
        let (mut current, mut side) = (Source::Input, input_side);
        let (mut blocks, mut heads, mut fcs, mut after_projection) = (0, 0, 0, false);
        let last = layers.len().saturating_sub(1);
        for (i, l) in layers.iter().enumerate() {
            // The wiring rule is the core's, stated once.
            let handcount_core::blob::Wiring { adds, added_by } =
                handcount_core::blob::wiring(|j| layers.get(j).map(|l| l.kind), i);
            if l.kind == Kind::Shortcut {
                steps.push(Step { reads: current, writes: None, adds: None, added_by });
                blocks += 1;
                continue;
            }
            let name = if i == last {
                "logits".to_string()
            } else {
                match l.kind {
                    Kind::Conv if i == 0 => "stem".into(),
                    Kind::Conv if adds.is_some() => format!("block{blocks}.out"),
                    Kind::Conv if layers[i - 1].kind == Kind::Shortcut => format!("block{blocks}.conv1"),
                    Kind::Conv => format!("conv{}", i + 1),
                    Kind::GlobalAveragePool => "pool".into(),
                    Kind::Flatten => "flatten".into(),
                    Kind::Dense if l.projection => "projection".into(),
                    Kind::Dense if after_projection => {
                        fcs += 1;
                        format!("fc{fcs}")
                    }
                    _ => {
                        heads += 1;
                        format!("head{heads}")
                    }
                }
            };
            side = match l.kind {
                Kind::Conv => handcount_core::kernels::out_side(side, l.k, l.stride),
                _ => 1,
            };
            let writes = tensors.len();
            tensors.push(TensorInfo { name, channels: l.c_out, side, layer: i, z_prime: false });
            if l.projection {
                tensors.push(TensorInfo { name: "z'".into(), channels: l.c_out, side: 1, layer: i, z_prime: true });
                after_projection = true;
            }
            steps.push(Step { reads: current, writes: Some(writes), adds, added_by: None });
            current = Source::Tensor(tensors.len() - 1);
        }
        Graph { layers, steps, tensors }
    }

    /// What is wrong with the layer list as a network the blob can hold
    /// (the rules in the module text), if anything: every pass over it
    /// relies on these.
    pub fn check(&self) -> Result<(), String> {
        let (n, l) = (self.layers.len(), &self.layers);
        if n == 0 || l[n - 1].kind != Kind::Dense {
            return Err("the last layer (the logits) is not a dense layer".into());
        }
        let mut vectors = false;
        for (i, (layer, step)) in l.iter().zip(&self.steps).enumerate() {
            let map = matches!(layer.kind, Kind::Conv | Kind::Shortcut);
            if map && vectors || layer.kind == Kind::Dense && !vectors {
                return Err(format!(
                    "layer {i} ({:?}) reads a {} ",
                    layer.kind,
                    if vectors { "vector" } else { "map" }
                ));
            }
            let to_vector = matches!(layer.kind, Kind::GlobalAveragePool | Kind::Flatten);
            if to_vector && vectors {
                return Err(format!("layer {i} ({:?}) reads a vector", layer.kind));
            }
            if layer.kind == Kind::Flatten {
                // The whole map it reads: a convolution's, every cell's channels.
                let map = match step.reads {
                    Source::Tensor(t) if self.is_map(t) => Some(&self.tensors[t]),
                    _ => None,
                };
                if map.is_none_or(|m| m.channels * m.side * m.side != layer.c_out) {
                    return Err(format!("the flatten at layer {i} does not hold exactly the map before it"));
                }
            }
            vectors |= to_vector;
            if layer.kind == Kind::Shortcut {
                let adder = step.added_by.map(|a| &l[a]);
                if adder.is_none_or(|a| a.c_out != layer.c_out || l[i + 1].kind != Kind::Conv) {
                    return Err(format!("the shortcut at layer {i} has no convolution of its width two layers on"));
                }
            }
        }
        let projections = self.tensors.iter().filter(|t| t.z_prime).count();
        if projections != 1 || l[n - 1].projection {
            return Err(format!("{projections} projection layers before the classifier; the blob holds one"));
        }
        Ok(())
    }

    /// A layer's bias sets tensor `t` (not the pool's, nor `z'`), so bias
    /// correction can move it.
    pub fn has_bias(&self, t: usize) -> bool {
        let info = &self.tensors[t];
        !info.z_prime && matches!(self.layers[info.layer].kind, Kind::Conv | Kind::Dense)
    }

    /// The layers that read tensor `t`.
    pub fn readers(&self, t: usize) -> impl Iterator<Item = usize> + '_ {
        self.steps.iter().enumerate().filter(move |(_, s)| s.reads == Source::Tensor(t)).map(|(i, _)| i)
    }

    /// The channels of what layer `i` reads (the input's for the first).
    pub fn input_channels(&self, i: usize, input_channels: usize) -> usize {
        match self.steps[i].reads {
            Source::Input => input_channels,
            Source::Tensor(t) => self.tensors[t].channels,
        }
    }

    /// The side of what layer `i` reads.
    pub fn input_side(&self, i: usize, input_side: usize) -> usize {
        match self.steps[i].reads {
            Source::Input => input_side,
            Source::Tensor(t) => self.tensors[t].side,
        }
    }

    /// Tensors from which a forward pass can go on by running the layers
    /// after the one that wrote it, with nothing else from before (no
    /// shortcut pending, no Fourier stage owed): where an int8 pass can
    /// hand over to a float one. The projection's own output is not one
    /// (the Fourier stage after it belongs to its layer); `z'` is.
    pub fn handovers(&self) -> Vec<usize> {
        (0..self.tensors.len())
            .filter(|&t| {
                let info = &self.tensors[t];
                let raw_projection = self.layers[info.layer].projection && !info.z_prime;
                let later_reads_earlier = self.steps[info.layer + 1..].iter().any(|s| {
                    let reads_earlier = match s.reads {
                        Source::Input => true,
                        Source::Tensor(r) => r < t,
                    };
                    reads_earlier || s.adds.is_some_and(|j| j <= info.layer)
                });
                !raw_projection && !later_reads_earlier
            })
            .collect()
    }

    /// Tensor `t` is a map (a convolution wrote it), not a vector.
    pub fn is_map(&self, t: usize) -> bool {
        self.layers[self.tensors[t].layer].kind == Kind::Conv
    }

    /// The tensors' names, in order.
    pub fn names(&self) -> Vec<String> {
        self.tensors.iter().map(|t| t.name.clone()).collect()
    }

    /// The logits' index: the last tensor.
    pub fn logits(&self) -> usize {
        self.tensors.len().saturating_sub(1)
    }

    /// How many int8 activation tensors the network writes: all but the
    /// logits (i32).
    pub fn activations(&self) -> usize {
        self.tensors.len().saturating_sub(1)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn shipped_shape(blocks: usize) -> Vec<LayerShape> {
        let conv = |stride| LayerShape { kind: Kind::Conv, projection: false, k: 3, stride, c_out: 8 };
        let mut l = vec![conv(2)];
        for _ in 0..blocks {
            l.extend([LayerShape { kind: Kind::Shortcut, k: 1, ..conv(2) }, conv(2), conv(1)]);
        }
        let dense = LayerShape { kind: Kind::Dense, projection: false, k: 1, stride: 1, c_out: 8 };
        l.extend([
            LayerShape { kind: Kind::GlobalAveragePool, ..dense },
            dense,
            LayerShape { projection: true, ..dense },
            dense,
            LayerShape { c_out: 6, ..dense },
        ]);
        l
    }

    #[test]
    fn the_shipped_layer_list_reads_as_the_network() {
        let g = Graph::new(shipped_shape(3), 64);
        assert_eq!(
            g.names(),
            [
                "stem",
                "block1.conv1",
                "block1.out",
                "block2.conv1",
                "block2.out",
                "block3.conv1",
                "block3.out",
                "pool",
                "head1",
                "projection",
                "z'",
                "fc1",
                "logits"
            ]
        );
        // Block 2: its shortcut (layer 4) and conv1 read block 1's output,
        // conv2 reads conv1's and adds the shortcut.
        assert_eq!(g.steps[4], Step { reads: Source::Tensor(2), writes: None, adds: None, added_by: Some(6) });
        assert_eq!(g.steps[5].reads, Source::Tensor(2));
        assert_eq!(g.steps[6], Step { reads: Source::Tensor(3), writes: Some(4), adds: Some(4), added_by: None });
        assert_eq!(g.steps[0].reads, Source::Input);
        // The projection writes itself and z'; fc1 reads z'.
        assert_eq!((g.steps[12].writes, g.steps[13].reads), (Some(9), Source::Tensor(10)));
        assert_eq!([g.tensors[0].side, g.tensors[2].side, g.tensors[6].side, g.tensors[7].side], [32, 16, 4, 1]);
        assert_eq!(g.readers(2).collect::<Vec<_>>(), [4, 5]);
        let handovers: Vec<String> = g.handovers().iter().map(|&t| g.tensors[t].name.clone()).collect();
        assert_eq!(
            handovers,
            ["stem", "block1.out", "block2.out", "block3.out", "pool", "head1", "z'", "fc1", "logits"]
        );
        assert_eq!(g.logits(), 12);
        let biased: Vec<bool> = (0..g.tensors.len()).map(|t| g.has_bias(t)).collect();
        assert_eq!(biased.iter().filter(|b| !**b).count(), 2, "the pool and z' have no bias of their own");
        assert_eq!(g.check(), Ok(()));
    }

    #[test]
    fn other_block_counts_wire_alike_and_broken_lists_are_named() {
        for blocks in [0, 1, 5] {
            let g = Graph::new(shipped_shape(blocks), 64);
            assert_eq!(g.check(), Ok(()), "{blocks} blocks");
            assert_eq!(g.tensors.len(), 1 + 2 * blocks + 6);
            assert_eq!(g.handovers().len(), 1 + blocks + 5);
        }
        let mut no_projection = shipped_shape(2);
        no_projection.iter_mut().for_each(|l| l.projection = false);
        assert!(Graph::new(no_projection, 64).check().unwrap_err().contains("projection"));
        let mut orphan = shipped_shape(1);
        orphan.remove(3); // the block's second convolution
        assert!(Graph::new(orphan, 64).check().unwrap_err().contains("shortcut"));
        let mut late_map = shipped_shape(1);
        late_map.swap(4, 3); // the pool before the block's last convolution
        assert!(Graph::new(late_map, 64).check().is_err());
    }
}
