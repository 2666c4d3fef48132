//! The synthetic rig's renderer: determinism, vertices landing on the pixels
//! drawn for them, and per-view visibility.

mod common;

use anyhow::Result;
use nalgebra::Point3;
use tofu_rig::rig::{Camera, Rig};
use tofu_rig::synth::face_model::FACE_VERTICES;
use tofu_rig::synth::render::vertex_visibility;
use tofu_rig::synth::{Exposure, FaceParams, Lighting, RenderedView, Subject, render_frame};

fn render(
    rig: &Rig,
    params: &FaceParams,
    subject: &Subject,
    noise_seed: u64,
) -> (Vec<Point3<f32>>, Vec<RenderedView>) {
    let exposures: Vec<Exposure> = (0..rig.cameras.len() as u64)
        .map(|camera| Exposure::for_frame(noise_seed, 0, camera))
        .collect();
    render_frame(
        common::face_model(),
        &subject.appearance,
        params,
        &rig.cameras,
        &Lighting::default(),
        &exposures,
    )
}

fn frontal_camera(rig: &Rig) -> &Camera {
    // The camera whose optical axis points most directly at the face (−z).
    rig.cameras
        .iter()
        .min_by(|a, b| {
            a.optical_axis_in_world()
                .z
                .total_cmp(&b.optical_axis_in_world().z)
        })
        .expect("rig has cameras")
}

#[test]
fn rendering_is_deterministic() -> Result<()> {
    let rig = Rig::load(&common::rig_config("sparse-4cam.toml"))?;
    let subject = Subject::sample(common::face_model(), 11);
    let params = FaceParams {
        identity: subject.identity.clone(),
        ..FaceParams::neutral()
    };
    let (_, first) = render(&rig, &params, &subject, 3);
    let (_, again) = render(&rig, &params, &subject, 3);
    let (_, other_noise) = render(&rig, &params, &subject, 4);
    for ((a, b), c) in first.iter().zip(&again).zip(&other_noise) {
        assert_eq!(a.image.as_raw(), b.image.as_raw());
        assert_ne!(a.image.as_raw(), c.image.as_raw());
    }
    // The same seed gives the same subject, texture included.
    let twin = Subject::sample(common::face_model(), 11);
    assert_eq!(twin.identity, subject.identity);
    assert_eq!(twin.appearance.albedo, subject.appearance.albedo);
    Ok(())
}

#[test]
fn a_vertex_projects_onto_the_pixel_drawn_for_it() -> Result<()> {
    let rig = Rig::load(&common::rig_config("synthetic-8cam.toml"))?;
    let model = common::face_model();
    let subject = Subject::sample(model, 5);
    let params = FaceParams {
        identity: subject.identity.clone(),
        ..FaceParams::neutral()
    };
    let (vertices, views) = render(&rig, &params, &subject, 0);
    let nose_tip = model.landmarks[30] as usize;
    // Cameras within 45° of the face's direction: for profile views the nose
    // tip sits on the silhouette, where the nearest pixel may be background.
    let facing = rig
        .cameras
        .iter()
        .zip(&views)
        .filter(|(c, _)| c.optical_axis_in_world().z < -std::f64::consts::FRAC_1_SQRT_2);
    let mut checked = 0;
    for (camera, view) in facing {
        checked += 1;
        let point = vertices[nose_tip].cast::<f64>();
        let pixel = camera
            .project(&point)
            .expect("nose in front of every camera");
        let (x, y) = (pixel.x.round() as u32, pixel.y.round() as u32);
        let depth = (camera.camera_from_world * point).z as f32;
        // The surface drawn at that pixel is the nose tip (within the depth
        // change across half a pixel of a steep surface).
        let drawn = view.depth_at(x, y);
        assert!(
            (drawn - depth).abs() < 0.002,
            "{}: drawn {drawn} m, vertex {depth} m",
            camera.name
        );
    }
    assert!(checked >= 4, "only {checked} cameras face the head");
    Ok(())
}

#[test]
fn visibility_separates_front_from_back() -> Result<()> {
    let rig = Rig::load(&common::rig_config("synthetic-8cam.toml"))?;
    let model = common::face_model();
    let subject = Subject::sample(model, 6);
    let params = FaceParams {
        identity: subject.identity.clone(),
        ..FaceParams::neutral()
    };
    let (vertices, views) = render(&rig, &params, &subject, 0);
    let camera = frontal_camera(&rig);
    let index = rig
        .cameras
        .iter()
        .position(|c| c.name == camera.name)
        .unwrap();
    let visible = vertex_visibility(&views[index], camera, &vertices, 0..vertices.len(), 0.003);
    assert!(
        visible[model.landmarks[30] as usize],
        "nose tip visible from the front"
    );
    // The rearmost vertex of the back of the head is hidden by the head.
    let back = (9409..11248)
        .min_by(|&a, &b| vertices[a].z.total_cmp(&vertices[b].z))
        .unwrap();
    assert!(!visible[back], "back of the head hidden from the front");
    let face_visible = visible[FACE_VERTICES].iter().filter(|&&v| v).count();
    assert!(
        face_visible > 3000,
        "only {face_visible} face vertices visible from the front"
    );
    // Drawn pixels over the face are not background.
    let pixel = camera
        .project(&vertices[model.landmarks[30] as usize].cast())
        .unwrap();
    let rgb = views[index]
        .image
        .get_pixel(pixel.x.round() as u32, pixel.y.round() as u32)
        .0;
    assert!(
        rgb.iter().map(|&c| c as u32).sum::<u32>() > 150,
        "skin at the nose: {rgb:?}"
    );
    Ok(())
}

#[test]
fn expression_archetypes_use_existing_blendshapes() {
    let model = common::face_model();
    for name in tofu_rig::synth::sample::archetype_blendshapes() {
        assert!(
            model.expression_index(name).is_some(),
            "{name} not in the model"
        );
    }
}

#[test]
fn shadows_sheen_backdrop_and_optics_change_what_they_should() -> Result<()> {
    let rig = Rig::load(&common::rig_config("sparse-4cam.toml"))?;
    let camera = frontal_camera(&rig).clone();
    let subject = Subject::sample(common::face_model(), 12);
    let params = FaceParams {
        identity: subject.identity.clone(),
        ..FaceParams::neutral()
    };
    let sharp = Exposure {
        noise_sigma: 0.0,
        ..Exposure::default()
    };
    let view = |lighting: &Lighting, exposure: &Exposure| {
        let (_, views) = render_frame(
            common::face_model(),
            &subject.appearance,
            &params,
            std::slice::from_ref(&camera),
            lighting,
            std::slice::from_ref(exposure),
        );
        views.into_iter().next().expect("one view")
    };
    let mean = |v: &RenderedView, face: bool| {
        let values: Vec<f64> = v
            .image
            .pixels()
            .zip(&v.depth_m)
            .filter(|(_, d)| d.is_finite() == face)
            .map(|(p, _)| p.0.iter().map(|&c| c as f64).sum::<f64>() / 3.0)
            .collect();
        values.iter().sum::<f64>() / values.len() as f64
    };
    // A light from above and in front: the chin shades the neck.
    let overhead = Lighting {
        ambient: 0.1,
        lights: vec![(nalgebra::Vector3::new(0.0, 0.8, 0.6).normalize(), 0.9)],
        light_colours: vec![[1.0; 3]],
        ..Lighting::default()
    };
    let unshadowed = view(&overhead, &sharp);
    let shadowed = view(
        &Lighting {
            shadows: true,
            ..overhead.clone()
        },
        &sharp,
    );
    let darker = unshadowed
        .image
        .pixels()
        .zip(shadowed.image.pixels())
        .filter(|(a, b)| b.0[0] + 10 < a.0[0])
        .count();
    let brighter = unshadowed
        .image
        .pixels()
        .zip(shadowed.image.pixels())
        .filter(|(a, b)| b.0[0] > a.0[0] + 1)
        .count();
    assert!(darker > 500, "shadows darkened only {darker} pixels");
    assert_eq!(brighter, 0, "a shadow brightened pixels");
    let sheen = view(
        &Lighting {
            specular: 0.3,
            ..overhead.clone()
        },
        &sharp,
    );
    assert!(mean(&sheen, true) > mean(&unshadowed, true) + 0.5);
    // The backdrop is drawn where no surface is, the face left alone.
    let bright_room = view(
        &Lighting {
            backdrop: [[0.8; 3], [0.6; 3]],
            ..overhead.clone()
        },
        &sharp,
    );
    assert!(mean(&bright_room, false) > 150.0);
    assert_eq!(mean(&bright_room, true), mean(&unshadowed, true));
    // Optics: vignetting darkens, blur and JPEG keep the mean brightness.
    let vignetted = view(
        &overhead,
        &Exposure {
            vignetting: 0.4,
            ..sharp
        },
    );
    assert!(mean(&vignetted, true) < mean(&unshadowed, true) - 1.0);
    let soft = view(
        &overhead,
        &Exposure {
            blur_px: 1.0,
            jpeg_quality: Some(70),
            ..sharp
        },
    );
    assert_ne!(soft.image.as_raw(), unshadowed.image.as_raw());
    assert!((mean(&soft, true) - mean(&unshadowed, true)).abs() < 4.0);
    Ok(())
}
