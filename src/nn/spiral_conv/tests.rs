//! Tests of SpiralConv, its fused kernel against the unfused orders, and the mesh hierarchy.

use super::*;
use crate::nn::test_support::{max_abs_diff, pool, values};
use candle_core::{DType, Device, Var};
use candle_nn::VarMap;

fn conv_with(
    weight: &[f32],
    bias: &[f32],
    index: Arc<SpiralIndex>,
    c_in: usize,
    c_out: usize,
    act: bool,
) -> SpiralConv {
    let map = VarMap::new();
    let vb = VarBuilder::from_varmap(&map, DType::F32, &Device::Cpu);
    let conv = SpiralConv::new(vb, index, c_in, c_out, act).unwrap();
    map.data().lock().unwrap()["weight"]
        .set(&Tensor::from_slice(weight, (c_out, weight.len() / c_out), &Device::Cpu).unwrap())
        .unwrap();
    map.data().lock().unwrap()["bias"]
        .set(&Tensor::from_slice(bias, c_out, &Device::Cpu).unwrap())
        .unwrap();
    conv
}

/// A triangle strip of 4 vertices, spiral length 3, vertex 3's last entry is padding.
fn tiny_index() -> Arc<SpiralIndex> {
    Arc::new(SpiralIndex::new(&[0, 1, 2, 1, 2, 0, 2, 3, 1, 3, 2, 4], 4, 3).unwrap())
}

#[test]
fn spiral_conv_matches_hand_computed_answer() {
    // C_in = 2, C_out = 1; weight [1, 6] over (pos0 c0, pos0 c1, pos1 c0, ...).
    let w = [1.0, 0.0, 0.0, 2.0, -1.0, 0.5];
    let conv = conv_with(&w, &[0.25], tiny_index(), 2, 1, false);
    let x =
        Tensor::from_slice(&[1f32, 2., 3., 4., 5., 6., 7., 8.], (1, 4, 2), &Device::Cpu).unwrap();
    // vertex 0: spiral [0,1,2]: 1*1 + 2*4 + (-1*5 + 0.5*6) + 0.25 = 1 + 8 - 2 + 0.25 = 7.25
    // vertex 1: [1,2,0]: 3 + 2*6 + (-1 + 1) + 0.25 = 15.25
    // vertex 2: [2,3,1]: 5 + 2*8 + (-3 + 2) + 0.25 = 20.25
    // vertex 3: [3,2,pad]: 7 + 2*6 + 0 + 0.25 = 19.25
    let expected = [7.25f32, 15.25, 20.25, 19.25];
    for order in [
        ConvOrder::Reference,
        ConvOrder::GatherFirst,
        ConvOrder::MatmulFirst,
        ConvOrder::Fused,
    ] {
        let y: Vec<f32> = conv
            .forward_with(&x, order)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        assert_eq!(y.len(), 4);
        for (a, b) in y.iter().zip(&expected) {
            assert!((a - b).abs() < 1e-5, "{order:?}: {y:?}");
        }
    }
}

#[test]
fn elu_applies_to_negative_outputs() {
    let conv = conv_with(&[-1.0, 0.0, 0.0], &[0.0], tiny_index(), 1, 1, true);
    let x = Tensor::from_slice(&[1f32, -2., 0., 0.], (1, 4, 1), &Device::Cpu).unwrap();
    let y: Vec<f32> = conv
        .forward(&x)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1()
        .unwrap();
    assert!((y[0] - ((-1f32).exp() - 1.0)).abs() < 1e-6);
    assert!((y[1] - 2.0).abs() < 1e-6);
}

#[test]
fn dummy_id_contributes_zeros() {
    // Every spiral slot but the first is padding: the output only sees the vertex itself,
    // whatever the weights of the padded slots are.
    let index = Arc::new(SpiralIndex::new(&[0, 2, 2, 1, 2, 2], 2, 3).unwrap());
    let conv = conv_with(&[2.0, 100.0, -100.0], &[0.0], index, 1, 1, false);
    let x = Tensor::from_slice(&[3f32, 5.], (1, 2, 1), &Device::Cpu).unwrap();
    for order in [
        ConvOrder::Reference,
        ConvOrder::GatherFirst,
        ConvOrder::MatmulFirst,
        ConvOrder::Fused,
    ] {
        let y: Vec<f32> = conv
            .forward_with(&x, order)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        assert_eq!(y, vec![6.0, 10.0], "{order:?}");
    }
}

#[test]
fn custom_gather_forward_and_backward_match_index_select() {
    let (h, _) = MeshHierarchy::grid(9, 7, &[9, 7]).unwrap();
    for (c_in, c_out) in [(5, 3), (3, 6)] {
        let map = VarMap::new();
        let vb = VarBuilder::from_varmap(&map, DType::F32, &Device::Cpu);
        let conv = SpiralConv::new(vb, h.level(0).clone(), c_in, c_out, true).unwrap();
        let x = Var::randn(0f32, 1.0, (2, 63, c_in), &Device::Cpu).unwrap();
        let g = Tensor::randn(0f32, 1.0, (2, 63, c_out), &Device::Cpu).unwrap();
        let reference = conv.forward_reference(x.as_tensor()).unwrap();
        let ref_grads = (&reference * &g)
            .unwrap()
            .sum_all()
            .unwrap()
            .backward()
            .unwrap();
        for order in [
            ConvOrder::GatherFirst,
            ConvOrder::MatmulFirst,
            ConvOrder::Fused,
        ] {
            let y = conv.forward_with(x.as_tensor(), order).unwrap();
            assert!(max_abs_diff(&y, &reference) < 1e-5, "{order:?} forward");
            let grads = (&y * &g).unwrap().sum_all().unwrap().backward().unwrap();
            let dx = max_abs_diff(grads.get(&x).unwrap(), ref_grads.get(&x).unwrap());
            assert!(dx < 1e-4, "{order:?} input grad {dx}");
            for var in map.all_vars() {
                let d = max_abs_diff(grads.get(&var).unwrap(), ref_grads.get(&var).unwrap());
                assert!(d < 1e-4, "{order:?} weight grad {d}");
            }
        }
    }
}

#[test]
fn fused_conv_matches_reference_across_many_tiles() {
    // 1200 vertices x 3 frames, L*C = 360: dozens of tiles, tiles crossing frame
    // boundaries, and more tiles than weight-gradient groups.
    let (h, _) = MeshHierarchy::grid(40, 30, &[9]).unwrap();
    let map = VarMap::new();
    let vb = VarBuilder::from_varmap(&map, DType::F32, &Device::Cpu);
    let conv = SpiralConv::new(vb, h.level(0).clone(), 40, 7, true).unwrap();
    let x = Var::randn(0f32, 1.0, (3, 1200, 40), &Device::Cpu).unwrap();
    let g = Tensor::randn(0f32, 1.0, (3, 1200, 7), &Device::Cpu).unwrap();
    let reference = conv.forward_reference(x.as_tensor()).unwrap();
    let fused = conv.forward_with(x.as_tensor(), ConvOrder::Fused).unwrap();
    assert!(max_abs_diff(&reference, &fused) < 1e-4);
    let rg = (&reference * &g)
        .unwrap()
        .sum_all()
        .unwrap()
        .backward()
        .unwrap();
    let fg = (&fused * &g)
        .unwrap()
        .sum_all()
        .unwrap()
        .backward()
        .unwrap();
    assert!(max_abs_diff(rg.get(&x).unwrap(), fg.get(&x).unwrap()) < 1e-4);
    for var in map.all_vars() {
        let (a, b) = (rg.get(&var).unwrap(), fg.get(&var).unwrap());
        let scale: f32 = a.abs().unwrap().max_all().unwrap().to_scalar().unwrap();
        assert!(
            max_abs_diff(a, b) < 1e-5 * scale.max(1.0) * 10.0,
            "weight grad"
        );
    }
    // deterministic: the same gradient twice, bit for bit
    let again = (&conv.forward(x.as_tensor()).unwrap() * &g)
        .unwrap()
        .sum_all()
        .unwrap()
        .backward()
        .unwrap();
    for var in map.all_vars() {
        assert_eq!(
            max_abs_diff(fg.get(&var).unwrap(), again.get(&var).unwrap()),
            0.0
        );
    }
}

#[test]
fn split_linear_parts_equal_concatenated_conv() {
    let (h, _) = MeshHierarchy::grid(6, 5, &[7]).unwrap();
    let map = VarMap::new();
    let vb = VarBuilder::from_varmap(&map, DType::F32, &Device::Cpu);
    let conv = SpiralConv::new(vb, h.level(0).clone(), 5, 4, true).unwrap();
    let a = Var::randn(0f32, 1.0, (3, 30, 3), &Device::Cpu).unwrap();
    let b = Var::randn(0f32, 1.0, (1, 30, 2), &Device::Cpu).unwrap();
    let (a, b) = (a.as_tensor(), b.as_tensor());
    let joined = Tensor::cat(&[a, &b.broadcast_as((3, 30, 2)).unwrap()], 2).unwrap();
    let full = conv.forward_reference(&joined).unwrap();
    let pa = conv.linear_part(a, 0..3).unwrap();
    let pb = conv.linear_part(b, 3..5).unwrap();
    let split = conv.finish(&pa.broadcast_add(&pb).unwrap()).unwrap();
    assert!(max_abs_diff(&full, &split) < 1e-5);
    // the fused join (identity part folded into a per-vertex bias) and its gradients
    let fused = conv.forward_joined(a, &pb).unwrap();
    assert!(max_abs_diff(&full, &fused) < 1e-5);
    let g = Tensor::randn(0f32, 1.0, (3, 30, 4), &Device::Cpu).unwrap();
    let gf = (&full * &g).unwrap().sum_all().unwrap().backward().unwrap();
    let gj = (&fused * &g)
        .unwrap()
        .sum_all()
        .unwrap()
        .backward()
        .unwrap();
    let mut checked = 0;
    for t in [a, b]
        .into_iter()
        .cloned()
        .chain(map.all_vars().iter().map(|v| v.as_tensor().clone()))
    {
        let d = max_abs_diff(gf.get(&t).unwrap(), gj.get(&t).unwrap());
        assert!(d < 1e-4, "gradient differs by {d}");
        checked += 1;
    }
    assert_eq!(checked, 4);
}

#[test]
fn forward_up_equals_conv_of_upsampled_features() {
    let (h, _) = MeshHierarchy::grid(12, 10, &[9, 7]).unwrap();
    let map = VarMap::new();
    let vb = VarBuilder::from_varmap(&map, DType::F32, &Device::Cpu);
    let conv = SpiralConv::new(vb, h.level(0).clone(), 6, 5, true).unwrap();
    let coarse = Var::randn(0f32, 1.0, (2, 30, 4), &Device::Cpu).unwrap();
    let skip = Var::randn(0f32, 1.0, (1, 120, 2), &Device::Cpu).unwrap();
    let (c, s) = (coarse.as_tensor(), skip.as_tensor());
    let up = h.up(0).forward(c).unwrap();
    let joined = Tensor::cat(&[&up, &s.broadcast_as((2, 120, 2)).unwrap()], 2).unwrap();
    let reference = conv.forward_reference(&joined).unwrap();
    let part = conv.linear_part(s, 4..6).unwrap();
    let fused = conv.forward_up(c, h.up_spiral(0), Some(&part)).unwrap();
    assert!(max_abs_diff(&reference, &fused) < 1e-5);
    let g = Tensor::randn(0f32, 1.0, (2, 120, 5), &Device::Cpu).unwrap();
    let gr = (&reference * &g)
        .unwrap()
        .sum_all()
        .unwrap()
        .backward()
        .unwrap();
    let gf = (&fused * &g)
        .unwrap()
        .sum_all()
        .unwrap()
        .backward()
        .unwrap();
    for t in [c, s]
        .into_iter()
        .cloned()
        .chain(map.all_vars().iter().map(|v| v.as_tensor().clone()))
    {
        let d = max_abs_diff(gr.get(&t).unwrap(), gf.get(&t).unwrap());
        assert!(d < 1e-4, "gradient differs by {d}");
    }
    // without a join the coarse input must carry every channel
    assert!(conv.forward_up(c, h.up_spiral(0), None).is_err());
}

#[test]
fn grid_hierarchy_resamples_constants_exactly() {
    let (h, pos) = MeshHierarchy::grid(10, 9, &[9, 9, 7]).unwrap();
    assert_eq!(h.vertex_counts(), vec![90, 25, 9]);
    assert_eq!(pos.len(), 90);
    // up-sampling weights sum to one: a constant field stays constant
    let ones = Tensor::ones((1, 25, 2), DType::F32, &Device::Cpu).unwrap();
    let up = h.up(0).forward(&ones).unwrap();
    assert_eq!(up.dims(), &[1, 90, 2]);
    let d = (up - 1.0)
        .unwrap()
        .abs()
        .unwrap()
        .max_all()
        .unwrap()
        .to_scalar::<f32>()
        .unwrap();
    assert!(d < 1e-6);
    // down then up reproduces a field that is linear along the grid (barycentric exactness)
    let lin: Vec<f32> = (0..90)
        .map(|i| (i % 10) as f32 + 2.0 * (i / 10) as f32)
        .collect();
    let x = Tensor::from_slice(&lin, (1, 90, 1), &Device::Cpu).unwrap();
    let back = h.up(0).forward(&h.down(0).forward(&x).unwrap()).unwrap();
    let inner: Vec<f32> = back.flatten_all().unwrap().to_vec1().unwrap();
    for r in 0..9 {
        for c in 0..9 {
            assert!(
                (inner[r * 10 + c] - lin[r * 10 + c]).abs() < 1e-5,
                "({r},{c})"
            );
        }
    }
}

#[test]
fn bad_hierarchies_are_rejected() {
    let spirals = [0u32, 1, 1, 0];
    let level0 = LevelSpec {
        vertex_count: 2,
        spiral_len: 2,
        spirals: &spirals,
    };
    let level1 = LevelSpec {
        vertex_count: 1,
        spiral_len: 1,
        spirals: &[0],
    };
    let good = TransitionSpec {
        down: &[1],
        up_ids: &[[0, 0, 0], [0, 0, 0]],
        up_weights: &[[1.0, 0.0, 0.0]; 2],
    };
    assert!(MeshHierarchy::new(&[level0, level1], &[good]).is_ok());
    let bad_down = TransitionSpec { down: &[2], ..good };
    assert!(matches!(
        MeshHierarchy::new(&[level0, level1], &[bad_down]),
        Err(HierarchyError::Transition { which: "down", .. })
    ));
    let short = TransitionSpec {
        up_ids: &[[0, 0, 0]],
        ..good
    };
    assert!(matches!(
        MeshHierarchy::new(&[level0, level1], &[short]),
        Err(HierarchyError::Size { .. })
    ));
    assert!(matches!(
        MeshHierarchy::new(&[level0], &[good]),
        Err(HierarchyError::Count { .. })
    ));
}

#[test]
fn few_rows_split_by_output_columns_give_the_same_bits_on_any_thread_count() {
    // a batch-1 coarse level's shape (level 4: 27 rows, 7 x 256 inputs, 128 outputs): the
    // column blocks, and so each value's GEMM blocking, must not follow the pool
    let (h, _) = MeshHierarchy::grid(6, 5, &[7]).unwrap();
    let map = VarMap::new();
    let vb = VarBuilder::from_varmap(&map, DType::F32, &Device::Cpu);
    let conv = SpiralConv::new(vb, h.level(0).clone(), 256, 128, true).unwrap();
    let x = Tensor::randn(0f32, 1.0, (1, 30, 256), &Device::Cpu).unwrap();
    let w_t = conv.transposed_weight().unwrap();
    let decoded: Vec<_> = [1, 2, 3]
        .map(|threads| {
            pool(threads).install(|| {
                (
                    values(&conv.forward(&x).unwrap()),
                    values(&conv.forward_transposed(&x, &w_t).unwrap()),
                )
            })
        })
        .into();
    for (threads, d) in [2, 3].iter().zip(&decoded[1..]) {
        assert!(d.0 == decoded[0].0, "forward, {threads} threads against 1");
        assert!(
            d.1 == decoded[0].1,
            "forward_transposed, {threads} threads against 1"
        );
    }
}

#[test]
fn few_rows_split_by_output_columns_match_the_reference() {
    // 2 x 30 rows: fewer than the row tiles' floor, so the product runs per block of output
    // columns (on any thread count: blocks of 32 and 8 of the 40 columns)
    let (h, _) = MeshHierarchy::grid(6, 5, &[7]).unwrap();
    let map = VarMap::new();
    let vb = VarBuilder::from_varmap(&map, DType::F32, &Device::Cpu);
    let conv = SpiralConv::new(vb, h.level(0).clone(), 5, 40, true).unwrap();
    let x = Tensor::randn(0f32, 1.0, (2, 30, 5), &Device::Cpu).unwrap();
    let bias = Tensor::randn(0f32, 1.0, 40, &Device::Cpu).unwrap();
    map.data().lock().unwrap()["bias"].set(&bias).unwrap();
    let reference = conv.forward_reference(&x).unwrap();
    let w_t = conv.transposed_weight().unwrap();
    for threads in [1, 3] {
        let (fused, once) = pool(threads).install(|| {
            (
                conv.forward(&x).unwrap(),
                conv.forward_transposed(&x, &w_t).unwrap(),
            )
        });
        assert_eq!(fused.dims(), [2, 30, 40]);
        assert!(max_abs_diff(&reference, &fused) < 1e-5, "{threads} threads");
        assert!(max_abs_diff(&reference, &once) < 1e-5, "{threads} threads");
    }
}
