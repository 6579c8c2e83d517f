use super::*;
use nalgebra::{Matrix4, Rotation3, Vector3};

/// Pixel (x, y) to (x·sx, y·sy, z) mm, then rotated and moved.
fn placed(sx: f64, sy: f64, rotation: Rotation3<f64>, at: Vector3<f64>) -> Matrix4<f64> {
    let mut scale = Matrix4::identity();
    scale[(0, 0)] = sx;
    scale[(1, 1)] = sy;
    let mut pose = rotation.to_homogeneous();
    pose.fixed_view_mut::<3, 1>(0, 3).copy_from(&at);
    pose * scale
}

fn at_z(z: f64) -> Matrix4<f64> {
    placed(1.0, 1.0, Rotation3::identity(), Vector3::new(0.0, 0.0, z))
}

fn options(interpolation: Interpolation, compounding: Compounding) -> ReconstructOptions {
    ReconstructOptions {
        spacing_mm: 1.0,
        interpolation,
        compounding,
        fill_holes: false,
    }
}

fn reconstruct(
    grid: Grid,
    o: ReconstructOptions,
    frames: &[(Matrix4<f64>, Vec<f32>)],
    width: usize,
) -> (Volume, ReconstructSummary) {
    let mut r = Reconstructor::new(grid, o, None);
    for (m, pixels) in frames {
        let image = Image::rows(pixels, width, pixels.len() / width);
        r.insert(m, &image).unwrap();
    }
    r.finish()
}

#[test]
fn the_box_bounds_every_corner_pixel_with_the_origin_at_its_minimum() {
    let tilted = placed(
        0.5,
        0.25,
        Rotation3::from_axis_angle(&Vector3::y_axis(), 0.3),
        Vector3::new(-2.0, 1.0, 3.0),
    );
    let frames = [at_z(0.0), tilted];
    let grid = Grid::bounding(frames, ClipRect::whole(9, 17), 0.5).unwrap();
    let mut lo = Vector3::repeat(f64::INFINITY);
    let mut hi = Vector3::repeat(f64::NEG_INFINITY);
    for m in frames {
        for (x, y) in [(0.0, 0.0), (8.0, 0.0), (0.0, 16.0), (8.0, 16.0)] {
            let p = (m * nalgebra::Vector4::new(x, y, 0.0, 1.0)).xyz();
            lo = lo.inf(&p);
            hi = hi.sup(&p);
        }
    }
    assert!((grid.origin - lo).norm() < 1e-12, "{grid:?}");
    for axis in 0..3 {
        let last = grid.origin[axis] + (grid.dims[axis] - 1) as f64 * 0.5;
        assert!(last >= hi[axis] - 1e-9, "axis {axis}: {grid:?}");
        assert!(
            last < hi[axis] + 0.5,
            "axis {axis}: one voxel too many: {grid:?}"
        );
    }
    // An extent of exactly 8 voxels is 9 voxels.
    let flat = Grid::bounding([at_z(0.0)], ClipRect::whole(9, 5), 1.0).unwrap();
    assert_eq!(flat.dims, [9, 5, 1]);
}

#[test]
fn a_frame_on_the_grid_is_pasted_as_it_is() {
    let pixels: Vec<f32> = (0..12).map(|v| v as f32 * 10.0).collect();
    for interpolation in [Interpolation::Nearest, Interpolation::Linear] {
        let frames = [(at_z(0.0), pixels.clone())];
        let grid = Grid::bounding([at_z(0.0)], ClipRect::whole(4, 3), 1.0).unwrap();
        let (v, s) = reconstruct(grid, options(interpolation, Compounding::Mean), &frames, 4);
        assert_eq!(v.values, pixels, "{interpolation:?}");
        assert!(v.filled.iter().all(|&f| f));
        assert_eq!((s.pixels_pasted, s.pixels_outside), (12, 0));
        assert_eq!(s.voxels_reached, 12);
    }
}

#[test]
fn a_pixel_between_voxels_is_shared_by_linear_weights() {
    // One pixel at (0.25, 0, 0.5) in a 2 x 1 x 2 grid.
    let grid = Grid {
        origin: Vector3::zeros(),
        spacing_mm: 1.0,
        dims: [2, 1, 2],
    };
    let m = placed(
        1.0,
        1.0,
        Rotation3::identity(),
        Vector3::new(0.25, 0.0, 0.5),
    );
    let mut r = Reconstructor::new(
        grid,
        options(Interpolation::Linear, Compounding::Mean),
        None,
    );
    r.insert(&m, &Image::rows(&[8.0], 1, 1)).unwrap();
    assert_eq!(r.weight, vec![0.375, 0.125, 0.375, 0.125]);
    let (v, _) = r.finish();
    assert_eq!(v.values, vec![8.0; 4]);
    // Nearest: the voxel at (0, 0, 1) (0.5 rounds away from zero).
    let mut r = Reconstructor::new(
        grid,
        options(Interpolation::Nearest, Compounding::Mean),
        None,
    );
    r.insert(&m, &Image::rows(&[8.0], 1, 1)).unwrap();
    let (v, _) = r.finish();
    assert_eq!(v.filled, vec![false, false, true, false]);
}

#[test]
fn voxels_reached_twice_are_compounded() {
    let grid = Grid::bounding([at_z(0.0)], ClipRect::whole(2, 1), 1.0).unwrap();
    let frames = [(at_z(0.0), vec![10.0, 40.0]), (at_z(0.0), vec![30.0, 20.0])];
    let cases = [
        (Compounding::Mean, vec![20.0, 30.0]),
        (Compounding::Maximum, vec![30.0, 40.0]),
        (Compounding::Latest, vec![30.0, 20.0]),
    ];
    for (compounding, expected) in cases {
        for interpolation in [Interpolation::Nearest, Interpolation::Linear] {
            let (v, _) = reconstruct(grid, options(interpolation, compounding), &frames, 2);
            assert_eq!(v.values, expected, "{compounding:?} {interpolation:?}");
        }
    }
    let reversed = [frames[1].clone(), frames[0].clone()];
    let (v, _) = reconstruct(
        grid,
        options(Interpolation::Nearest, Compounding::Latest),
        &reversed,
        2,
    );
    assert_eq!(v.values, vec![10.0, 40.0]);
}

#[test]
fn holes_between_b_scans_are_filled_and_the_swept_region_does_not_grow() {
    // B-scans at z = 2 and z = 4 (and z = 7, three voxels after) in a grid of z 0..=9.
    let grid = Grid {
        origin: Vector3::zeros(),
        spacing_mm: 1.0,
        dims: [4, 4, 10],
    };
    let frames = [
        (at_z(2.0), vec![10.0; 16]),
        (at_z(4.0), vec![30.0; 16]),
        (at_z(7.0), vec![60.0; 16]),
    ];
    let mut o = options(Interpolation::Nearest, Compounding::Mean);
    o.fill_holes = true;
    let (v, s) = reconstruct(grid, o, &frames, 4);
    let plane = |z: usize| -> Vec<(bool, f32)> {
        (0..16)
            .map(|n| (v.filled[z * 16 + n], v.values[z * 16 + n]))
            .collect()
    };
    for z in [0, 1, 8, 9] {
        assert!(plane(z).iter().all(|&(f, _)| !f), "z = {z}: {:?}", plane(z));
    }
    assert!(
        plane(3).iter().all(|&(f, v)| f && (v - 20.0).abs() < 1e-4),
        "{:?}",
        plane(3)
    );
    // Two voxels between z = 4 and z = 7: nearer the nearer B-scan.
    for (z, lo, hi) in [(5, 30.0, 45.0), (6, 45.0, 60.0)] {
        assert!(
            plane(z).iter().all(|&(f, v)| f && v > lo && v < hi),
            "z = {z}: {:?}",
            plane(z)
        );
    }
    assert_eq!(s.voxels_reached, 48);
    assert_eq!(s.holes_filled, 48);
    // Without the option nothing is filled.
    let (v, _) = reconstruct(
        grid,
        options(Interpolation::Nearest, Compounding::Mean),
        &frames,
        4,
    );
    assert_eq!(v.filled.iter().filter(|&&f| f).count(), 48);
}

#[test]
fn a_clip_rectangle_limits_the_pixels_and_the_box() {
    let clip = ClipRect {
        x: 1,
        y: 2,
        width: 2,
        height: 3,
    };
    let grid = Grid::bounding([at_z(0.0)], clip, 1.0).unwrap();
    assert_eq!(grid.dims, [2, 3, 1]);
    assert_eq!(grid.origin, Vector3::new(1.0, 2.0, 0.0));
    let pixels: Vec<f32> = (0..30).map(|v| v as f32).collect();
    let mut r = Reconstructor::new(
        grid,
        options(Interpolation::Nearest, Compounding::Mean),
        Some(clip),
    );
    r.insert(&at_z(0.0), &Image::rows(&pixels, 5, 6)).unwrap();
    let (v, s) = r.finish();
    assert_eq!(v.values, vec![11.0, 12.0, 16.0, 17.0, 21.0, 22.0]);
    assert_eq!((s.pixels_pasted, s.pixels_outside), (6, 0));
    let too_wide = ClipRect { x: 4, ..clip };
    assert!(matches!(
        too_wide.inside(5, 6),
        Err(ReconstructError::Clip { .. })
    ));
}

#[test]
fn column_major_images_are_read_as_columns() {
    // Vector after vector: (x, y) at x·height + y.
    let pixels = [1.0, 2.0, 3.0, 4.0, 5.0, 6.0];
    let grid = Grid::bounding([at_z(0.0)], ClipRect::whole(2, 3), 1.0).unwrap();
    let mut r = Reconstructor::new(
        grid,
        options(Interpolation::Nearest, Compounding::Mean),
        None,
    );
    r.insert(&at_z(0.0), &Image::columns(&pixels, 2, 3))
        .unwrap();
    let (v, _) = r.finish();
    assert_eq!(v.values, vec![1.0, 4.0, 2.0, 5.0, 3.0, 6.0]);
}

#[test]
fn pixels_outside_a_given_grid_are_counted_and_left_out() {
    let grid = Grid {
        origin: Vector3::zeros(),
        spacing_mm: 1.0,
        dims: [2, 2, 1],
    };
    let (v, s) = reconstruct(
        grid,
        options(Interpolation::Linear, Compounding::Mean),
        &[(at_z(0.0), vec![5.0; 9])],
        3,
    );
    assert_eq!((s.pixels_pasted, s.pixels_outside), (4, 5));
    assert_eq!(v.values, vec![5.0; 4]);
}

#[test]
fn refusals_name_what_is_wrong() {
    let clip = ClipRect::whole(4, 4);
    assert_eq!(
        Grid::bounding(std::iter::empty(), clip, 1.0),
        Err(ReconstructError::NoFrames)
    );
    assert_eq!(
        Grid::bounding([at_z(0.0)], clip, 0.0),
        Err(ReconstructError::Spacing(0.0))
    );
    let mut bad = at_z(0.0);
    bad[(3, 0)] = 1.0;
    assert_eq!(
        Grid::bounding([at_z(0.0), bad], clip, 1.0),
        Err(ReconstructError::Transform { frame: 1 })
    );
    let far = placed(1.0, 1.0, Rotation3::identity(), Vector3::new(0.0, 0.0, 1e6));
    let e = Grid::bounding([at_z(0.0), far], ClipRect::whole(1000, 1000), 0.01).unwrap_err();
    assert!(matches!(e, ReconstructError::TooLarge { .. }), "{e}");
    assert!(e.to_string().contains("larger spacing"), "{e}");
}

#[test]
fn cross_correlation_is_one_for_the_same_volume_and_minus_one_for_its_negative() {
    let grid = Grid::bounding([at_z(0.0)], ClipRect::whole(3, 2), 1.0).unwrap();
    let a = Volume {
        grid,
        values: vec![1.0, 2.0, 4.0, 8.0, 0.0, 3.0],
        filled: vec![true, true, true, true, false, true],
    };
    let mut b = a.clone();
    b.values = a.values.iter().map(|v| 100.0 - 2.0 * v).collect();
    let (same, n) = normalised_cross_correlation(&a, &a).unwrap();
    assert!((same - 1.0).abs() < 1e-12 && n == 5);
    let (negative, _) = normalised_cross_correlation(&a, &b).unwrap();
    assert!((negative + 1.0).abs() < 1e-12);
    let mut other = a.clone();
    other.grid.spacing_mm = 2.0;
    assert_eq!(normalised_cross_correlation(&a, &other), None);
}

#[test]
fn the_elevation_reslice_has_depth_down_and_elevation_across() {
    let grid = Grid {
        origin: Vector3::zeros(),
        spacing_mm: 1.0,
        dims: [3, 4, 5],
    };
    let values: Vec<f32> = (0..grid.voxels()).map(|n| n as f32).collect();
    let v = Volume {
        grid,
        filled: vec![true; values.len()],
        values,
    };
    let (w, h, slice) = v.elevation_reslice(1);
    assert_eq!((w, h), (5, 4));
    for j in 0..4 {
        for k in 0..5 {
            assert_eq!(slice[j * 5 + k], grid.index(1, j, k) as f32);
        }
    }
}
