//! The one place that knows every algorithm: which plan is the default for a shape, which plans
//! fit it, which the tuner times, and how a plan runs. Each algorithm's module answers for its
//! own plans; this asks them all.

use super::direct;
use super::dots;
use super::geometry::Geometry;
use super::im2col;
use super::isa::Isa;
use super::machine::Machine;
use super::output::Epilogue;
use super::packing::Weight;
use super::plan::Direct;
use super::plan::{Dots, Im2col, Pass, Plan, Tiling};
use super::winograd;

impl Plan {
    /// The plan used where nothing was tuned: dot products for a forward pass with few
    /// output columns and a weight that streams from memory, a direct convolution for the
    /// other strided forward passes on AVX-512, else im2col.
    pub fn default_for(pass: Pass, g: &Geometry, machine: &Machine) -> Plan {
        if Dots::is_default(pass, g, machine) {
            return Plan::Dots(Dots::default_for(g, rayon::current_num_threads()));
        }
        if Direct::is_default(pass, g, Isa::best()) {
            return Plan::Direct(Direct::default_for(g));
        }
        Plan::Im2col(Im2col::default_for(pass, g, machine))
    }

    /// Whether the plan can run `pass` on `g` (a cache entry may have been edited by hand).
    pub fn fits(&self, pass: Pass, g: &Geometry) -> bool {
        match self {
            Plan::Im2col(cuts) => cuts.fits(pass, g),
            Plan::Winograd(tiling) => tiling.fits(pass, g),
            Plan::Dots(cuts) => cuts.fits(pass),
            Plan::Direct(cut) => cut.fits(pass),
        }
    }
}

/// The plans timed for `pass` on `g`, the default first, then every algorithm's candidates
/// that fit, each once.
pub fn candidates(pass: Pass, g: &Geometry, machine: &Machine, threads: usize) -> Vec<Plan> {
    let offered = std::iter::once(Plan::default_for(pass, g, machine))
        .chain(
            Im2col::candidates(pass, g, machine, threads)
                .into_iter()
                .map(Plan::Im2col),
        )
        .chain(
            Dots::candidates(pass, g, threads)
                .into_iter()
                .map(Plan::Dots),
        )
        .chain(
            Direct::candidates(pass, g, machine, Isa::best().registers())
                .into_iter()
                .map(Plan::Direct),
        )
        .chain(
            Tiling::candidates(pass, g, machine)
                .into_iter()
                .map(Plan::Winograd),
        );
    let mut unique = Vec::new();
    for plan in offered {
        if plan.fits(pass, g) && !unique.contains(&plan) {
            unique.push(plan);
        }
    }
    unique
}

/// The forward pass by `plan` (one that [`Plan::fits`] it): `y = conv(x, w)`, then
/// `epilogue`.
pub fn forward_by(
    plan: Plan,
    x: &[f32],
    w: Weight,
    g: &Geometry,
    epilogue: Option<Epilogue>,
) -> Vec<f32> {
    match plan {
        Plan::Im2col(cuts) => im2col::forward(x, w.values, g, epilogue, cuts),
        Plan::Winograd(tiling) => winograd::forward(x, w, g, epilogue, tiling),
        Plan::Dots(cuts) => dots::forward(x, w.values, g, epilogue, cuts),
        Plan::Direct(cut) => direct::forward(x, w, g, epilogue, cut),
    }
}

/// The input gradient by `plan`. Dot products and direct convolutions compute the forward
/// pass only ([`Plan::fits`] says so, and the tuner offers neither), so those plans run
/// im2col's default cut.
pub fn input_grad_by(plan: Plan, dy: &[f32], w: &[f32], g: &Geometry) -> Vec<f32> {
    match plan {
        Plan::Im2col(cuts) => im2col::input_grad(dy, w, g, cuts),
        Plan::Winograd(tiling) => winograd::input_grad(dy, w, g, tiling),
        Plan::Dots(_) | Plan::Direct(_) => {
            let cuts = Im2col::default_for(Pass::InputGrad, g, Machine::current());
            im2col::input_grad(dy, w, g, cuts)
        }
    }
}

/// The weight gradient by `plan`, as [`input_grad_by`] runs the input gradient.
pub fn weight_grad_by(plan: Plan, x: &[f32], dy: &[f32], g: &Geometry) -> Vec<f32> {
    match plan {
        Plan::Im2col(cuts) => im2col::weight_grad(x, dy, g, cuts),
        Plan::Winograd(tiling) => winograd::weight_grad(x, dy, g, tiling),
        Plan::Dots(_) | Plan::Direct(_) => {
            let cuts = Im2col::default_for(Pass::WeightGrad, g, Machine::current());
            im2col::weight_grad(x, dy, g, cuts)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kernels::plan::{Along, Product};
    use crate::kernels::reference::{shape, test_machine};

    #[test]
    fn candidates_start_with_the_default_and_all_fit() {
        let machine = test_machine();
        for g in [
            shape(1),
            shape(32),
            Geometry {
                stride: [2, 2],
                ..shape(4)
            },
        ] {
            for pass in [Pass::Forward, Pass::InputGrad, Pass::WeightGrad] {
                let plans = candidates(pass, &g, &machine, 2);
                assert_eq!(plans[0], Plan::default_for(pass, &g, &machine));
                assert!(plans.iter().all(|p| p.fits(pass, &g)));
                let winograd = plans.iter().any(|p| matches!(p, Plan::Winograd(_)));
                let eligible = g.stride == [1, 1];
                assert_eq!(winograd, eligible, "{pass:?} {g:?}");
                let along = plans
                    .iter()
                    .any(|p| matches!(p, Plan::Winograd(t) if t.product == Product::AlongChannels));
                assert_eq!(along, eligible && pass == Pass::Forward, "{pass:?} {g:?}");
                let groups = plans
                    .iter()
                    .any(|p| matches!(p, Plan::Im2col(c) if c.out_blocks > 1));
                assert_eq!(
                    groups,
                    pass == Pass::Forward && g.batch < 4,
                    "{pass:?} {g:?}"
                );
            }
        }
    }

    #[test]
    fn dot_products_are_offered_for_few_columns_and_the_default_where_the_weight_streams() {
        let machine = test_machine();
        let is_dots = |p: &Plan| matches!(p, Plan::Dots(_));
        // 16 columns and a 192-byte weight: offered beside im2col, which stays the default.
        let small = Geometry {
            height: 4,
            width: 4,
            kernel: [1, 1],
            padding: [0, 0],
            ..shape(1)
        };
        // The deepest projection: one column and a 51 MB weight.
        let deep = Geometry::square(1, 512, 7, 512, [7, 7, 0]);
        let forward = candidates(Pass::Forward, &small, &machine, 2);
        assert!(
            forward.iter().any(is_dots) && !is_dots(&forward[0]),
            "{forward:?}"
        );
        let forward = candidates(Pass::Forward, &deep, &machine, 2);
        assert!(is_dots(&forward[0]), "{forward:?}");
        assert!(
            forward.iter().any(|p| matches!(p, Plan::Im2col(_))),
            "{forward:?}"
        );
        for pass in [Pass::InputGrad, Pass::WeightGrad] {
            for g in [small, deep] {
                let plans = candidates(pass, &g, &machine, 2);
                assert!(!plans.iter().any(is_dots), "{pass:?} {plans:?}");
                assert!(!is_dots(&Plan::default_for(pass, &g, &machine)));
            }
        }
        // Many columns: not offered.
        assert!(
            !candidates(Pass::Forward, &shape(1), &machine, 2)
                .iter()
                .any(is_dots)
        );
    }

    #[test]
    fn direct_convolutions_are_offered_forward_and_the_default_for_strided_layers() {
        let machine = test_machine();
        let is_direct = |p: &Plan| matches!(p, Plan::Direct(_));
        let stem = Geometry::square(2, 3, 32, 8, [7, 2, 3]);
        let shortcut = Geometry::square(2, 8, 16, 16, [1, 2, 0]);
        let same = Geometry::square(2, 8, 16, 8, [3, 1, 1]);
        let patchify = Geometry::square(2, 8, 14, 16, [7, 7, 0]);
        for g in [stem, shortcut, same, patchify] {
            let forward = candidates(Pass::Forward, &g, &machine, 2);
            let tiles: Vec<(usize, usize, Along)> = forward
                .iter()
                .filter_map(|p| match p {
                    Plan::Direct(d) => Some((d.rows, d.vectors, d.along)),
                    _ => None,
                })
                .collect();
            // Every tile along positions, and along output channels except for a projection.
            let offered = |along| {
                direct::tiles(Isa::best().registers())
                    .iter()
                    .filter(|&&(rows, vectors)| tiles.contains(&(rows, vectors, along)))
                    .count()
            };
            assert_eq!(
                offered(Along::Positions),
                direct::tiles(Isa::best().registers()).len(),
                "{g:?}"
            );
            let along_channels = if g == patchify {
                0
            } else {
                direct::tiles(Isa::best().registers()).len()
            };
            assert_eq!(offered(Along::Channels), along_channels, "{g:?}");
            for pass in [Pass::InputGrad, Pass::WeightGrad] {
                let plans = candidates(pass, &g, &machine, 2);
                assert!(!plans.iter().any(is_direct), "{pass:?} {plans:?}");
                assert!(!is_direct(&Plan::default_for(pass, &g, &machine)));
            }
        }
        // The default for a strided kernel that is not a patchify projection, where the CPU
        // runs the AVX-512 kernels; im2col's elsewhere.
        for g in [stem, shortcut] {
            let default = Plan::default_for(Pass::Forward, &g, &machine);
            assert_eq!(is_direct(&default), Isa::best().is_avx512(), "{g:?}");
        }
        for g in [same, patchify] {
            let default = Plan::default_for(Pass::Forward, &g, &machine);
            assert!(matches!(default, Plan::Im2col(_)), "{g:?}: {default:?}");
        }
    }
}
