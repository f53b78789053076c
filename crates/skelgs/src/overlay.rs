//! Skeleton overlays: joints and bones of a rig drawn over a render.

use skelgs_core::canvas::Canvas;
use skelgs_core::Camera;
use skelgs_rig::skeleton::Skeleton;

const BONE: [u8; 3] = [250, 200, 30];
const JOINT: [u8; 3] = [220, 40, 40];
const ROOT: [u8; 3] = [40, 90, 230];
const OUTLINE: [u8; 3] = [20, 20, 20];

/// Draws `skeleton` as seen by `camera` onto `canvas` (the camera's image). Joints
/// behind the camera are left out.
pub fn draw_skeleton(canvas: &mut Canvas, skeleton: &Skeleton, camera: &Camera) {
    let project = |j: usize| {
        let c = camera.to_camera(skeleton.positions[j]);
        (c.z > 1e-3).then(|| {
            (
                (camera.fx * c.x / c.z + camera.cx) as i64,
                (camera.fy * c.y / c.z + camera.cy) as i64,
            )
        })
    };
    let scale = (camera.width.max(camera.height) / 256).max(1) as i64;
    for (child, parent) in skeleton.bones() {
        if let (Some(a), Some(b)) = (project(child), project(parent)) {
            for d in -scale..=scale {
                canvas.line((a.0 + d, a.1), (b.0 + d, b.1), OUTLINE);
            }
            canvas.line(a, b, BONE);
            if scale > 1 {
                canvas.line((a.0, a.1 + 1), (b.0, b.1 + 1), BONE);
            }
        }
    }
    for j in 0..skeleton.len() {
        if let Some((x, y)) = project(j) {
            canvas.disc(x, y, 2 * scale + 1, OUTLINE);
            canvas.disc(
                x,
                y,
                2 * scale,
                if skeleton.parents[j] < 0 { ROOT } else { JOINT },
            );
        }
    }
}
