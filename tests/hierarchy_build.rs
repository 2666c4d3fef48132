//! The face-region hierarchy built from the ICT-FaceKit template: level
//! counts, reproduction of the template, and a binding that follows the mesh
//! across the mouth (the open jaw does not drag lip vertices across it).

mod common;

use nalgebra::Point3;
use tofu_rig::mesh::simplify::{build_hierarchy, upsample_positions};
use tofu_rig::synth::FaceParams;
use tofu_rig::synth::face_model::FACE_VERTICES;

const COUNTS: [usize; 3] = [3400, 1200, 341];

fn face_region_cm(points: &[Point3<f32>]) -> Vec<Point3<f32>> {
    points[FACE_VERTICES].iter().map(|p| p * 100.0).collect()
}

#[test]
fn face_hierarchy_reproduces_neutral_and_open_jaw_shapes() {
    let model = common::face_model();
    let topology = &model.face_topology;
    let neutral = face_region_cm(&model.evaluate(&FaceParams::neutral()));
    let mut params = FaceParams::neutral();
    params.expression[model.expression_index("jawOpen").expect("jawOpen")] = 1.0;
    let open = face_region_cm(&model.evaluate(&params));
    let built = build_hierarchy(
        &neutral,
        std::slice::from_ref(&open),
        &topology.triangles,
        &topology.vertex_uvs(),
        &COUNTS,
    )
    .expect("hierarchy");
    let h = &built.hierarchy;
    assert_eq!(h.levels[0].vertex_count, FACE_VERTICES.len());
    for (level, &count) in h.levels[1..].iter().zip(&COUNTS) {
        let n = level.vertex_count;
        assert!(n.abs_diff(count) * 100 <= count, "{n} vertices for {count}");
    }

    // Worst upsampling error allowed per level pair (cm): the unrefined
    // final step 1 → 0 matters most; coarser steps are refined afterwards.
    let limits_cm = [(0.1, 0.3), (0.25, 0.3), (1.2, 1.2)];
    let mut failures = Vec::new();
    for (l, &(neutral_limit, open_limit)) in limits_cm.iter().enumerate() {
        for (shape, name, limit) in [
            (&neutral, "neutral", neutral_limit),
            (&open, "jawOpen", open_limit),
        ] {
            let at = |ids: &[u32]| -> Vec<Point3<f32>> {
                ids.iter().map(|&t| shape[t as usize]).collect()
            };
            let fine = at(&built.template_ids[l]);
            let up = upsample_positions(
                &h.upsampling[l],
                &at(&built.template_ids[l + 1]),
                &h.levels[l + 1].faces,
            );
            let mut errors: Vec<f32> = fine.iter().zip(&up).map(|(a, b)| (a - b).norm()).collect();
            errors.sort_by(f32::total_cmp);
            let (median, worst) = (errors[errors.len() / 2], errors[errors.len() - 1]);
            println!(
                "{name}, level {} → {l}: median {median:.4} cm, worst {worst:.4} cm",
                l + 1
            );
            if worst > limit || median > 0.01 {
                failures.push(format!(
                    "{name} {} → {l}: median {median} worst {worst} cm",
                    l + 1
                ));
            }
        }
    }
    assert!(failures.is_empty(), "{failures:?}");
}
