//! The k-d tree search (kiddo) over states padded to a compiled width.

use std::num::NonZeroUsize;

use kiddo::{ImmutableKdTree, SquaredEuclidean};

use crate::error::{Error, Result};

/// kiddo's trees take their dimension as a const generic; the state's dimension is known only at
/// run time, so states are zero-padded to the next of a few widths (padding with zeros changes no
/// Euclidean distance) and one tree type per width is compiled.
macro_rules! padded_trees {
    ($($variant:ident = $width:literal),+) => {
        pub(super) enum Tree {
            $($variant(ImmutableKdTree<f32, $width>),)+
        }

        impl Tree {
            pub(super) fn build(points: &[f32], dim: usize) -> Result<Tree> {
                $(
                    if dim <= $width {
                        let padded: Vec<[f32; $width]> = points.chunks_exact(dim).map(|row| {
                            let mut p = [0f32; $width];
                            p[..dim].copy_from_slice(row);
                            p
                        }).collect();
                        let tree = ImmutableKdTree::new_from_slice(&padded).map_err(|e| Error::Runtime(format!("building the reference index: {e:?}")))?;
                        return Ok(Tree::$variant(tree));
                    }
                )+
                Err(Error::Usage(format!("--propose neighbours supports states of up to 64 dimensions, these have {dim}")))
            }

            /// (squared distance, reference row) of the `n` nearest points.
            pub(super) fn nearest(&self, query: &[f32], n: usize) -> Vec<(f32, usize)> {
                let n = NonZeroUsize::new(n).expect("at least one neighbour");
                match self {
                    $(Tree::$variant(tree) => {
                        let mut p = [0f32; $width];
                        p[..query.len()].copy_from_slice(query);
                        tree.query(&p).nearest_n::<SquaredEuclidean<f32>>(n).execute().into_iter().map(|r| (r.distance, r.item as usize)).collect()
                    })+
                }
            }
        }
    };
}

padded_trees!(W4 = 4, W8 = 8, W12 = 12, W16 = 16, W24 = 24, W32 = 32, W48 = 48, W64 = 64);
