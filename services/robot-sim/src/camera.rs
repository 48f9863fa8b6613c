//! Cameras by ray casting: one ray per pixel through rapier's query pipeline, Lambert shading
//! under a directional light plus ambient, optional shadow rays, procedural surface texture in
//! each collider's own frame (so texture moves with the object) and seeded sensor noise.
//! Rows are rendered in parallel with rayon; the result depends only on the world state.

use miles::robot::{Image, ImageEncoding};
use miles::se3::Pose;
use nalgebra::Vector3;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use rapier3d::prelude::*;
use rayon::prelude::*;

use crate::geometry::{from_rvec, to_rvec};
use crate::world::{Material, SimWorld, Texture};

/// Square wrist-camera sizes the robot supports.
pub const WRIST_SIZES: [u32; 3] = [64, 128, 224];
pub const DEFAULT_WRIST_SIZE: u32 = 128;

/// A pinhole camera: pose (camera frame: z forward, x right, y down) and vertical field of view.
#[derive(Debug, Clone, Copy)]
pub struct CameraSpec {
    pub pose: Pose,
    pub fov_y: f64,
    pub width: u32,
    pub height: u32,
}

/// Pixels per rayon task: enough to amortise scheduling, small enough to balance two cores.
const ROWS_PER_TASK: usize = 4;

/// Renders RGB8 pixels (row-major, top row first).
pub fn render(world: &SimWorld, cam: &CameraSpec) -> Vec<u8> {
    let (w, h) = (cam.width as usize, cam.height as usize);
    let mut rgb = vec![0u8; w * h * 3];
    let f = (h as f64 / 2.0) / (cam.fov_y / 2.0).tan();
    let origin = cam.pose.translation.vector;
    let rot = cam.pose.rotation;
    let phys = &world.phys;
    let (bodies, colliders) = (&phys.bodies, &phys.colliders);
    let (broad, narrow) = (&phys.broad_phase, &phys.narrow_phase);
    let materials = &world.materials;
    let light = world.lighting;
    let noise_seed = world
        .seed
        .wrapping_mul(0x9E37_79B9_7F4A_7C15)
        .wrapping_add(world.steps);
    rgb.par_chunks_mut(w * 3 * ROWS_PER_TASK)
        .enumerate()
        .for_each(|(chunk, buf)| {
            // The query pipeline borrows a dispatcher that is not `Sync`: one per task.
            let qp = broad.as_query_pipeline(
                narrow.query_dispatcher(),
                bodies,
                colliders,
                QueryFilter::default(),
            );
            let mut noise = (light.noise_std > 0.0).then(|| {
                (
                    ChaCha8Rng::seed_from_u64(
                        noise_seed ^ (chunk as u64).wrapping_mul(0xD1B5_4A32_D192_ED03),
                    ),
                    Normal::new(0.0, light.noise_std).expect("finite noise std"),
                )
            });
            for (r, row) in buf.chunks_mut(w * 3).enumerate() {
                let y = chunk * ROWS_PER_TASK + r;
                for x in 0..w {
                    let d_cam = Vector3::new(
                        x as f64 + 0.5 - w as f64 / 2.0,
                        y as f64 + 0.5 - h as f64 / 2.0,
                        f,
                    )
                    .normalize();
                    let dir = rot * d_cam;
                    let mut c = shade(&qp, materials, &light, &origin, &dir);
                    if let Some((rng, n)) = noise.as_mut() {
                        for ch in &mut c {
                            *ch += n.sample(rng) / 255.0;
                        }
                    }
                    for k in 0..3 {
                        row[x * 3 + k] = (c[k].clamp(0.0, 1.0) * 255.0 + 0.5) as u8;
                    }
                }
            }
        });
    rgb
}

fn shade(
    qp: &QueryPipeline<'_>,
    materials: &[Material],
    light: &crate::world::Lighting,
    origin: &Vector3<f64>,
    dir: &Vector3<f64>,
) -> [f64; 3] {
    let ray = Ray::new(to_rvec(origin), to_rvec(dir));
    let Some((handle, hit)) = qp.cast_ray_and_get_normal(&ray, 5.0, true) else {
        return background(dir);
    };
    let collider = &qp.colliders[handle];
    let p = origin + dir * hit.time_of_impact as f64;
    let mut n = from_rvec(hit.normal);
    if n.dot(dir) > 0.0 {
        n = -n;
    }
    let mat = materials
        .get(collider.user_data as usize)
        .copied()
        .unwrap_or(Material::plain(1.0, 0.0, 1.0));
    let local = from_rvec(collider.position().inverse_transform_point(to_rvec(&p)));
    let t = texture(&mat.texture, &local);
    let mut diffuse = n.dot(&light.direction).max(0.0) * light.intensity;
    if light.shadows && diffuse > 0.0 {
        let start = p + n * 2e-4;
        let shadow_ray = Ray::new(to_rvec(&start), to_rvec(&light.direction));
        if qp.cast_ray(&shadow_ray, 3.0, true).is_some() {
            diffuse = 0.0;
        }
    }
    let k = light.ambient + diffuse;
    [
        mat.color[0] as f64 * t * k,
        mat.color[1] as f64 * t * k,
        mat.color[2] as f64 * t * k,
    ]
}

/// A soft grey wall with a vertical gradient, so empty regions are not flat.
fn background(dir: &Vector3<f64>) -> [f64; 3] {
    let t = 0.5 * (dir.z + 1.0);
    [0.55 + 0.2 * t, 0.58 + 0.2 * t, 0.62 + 0.22 * t]
}

fn texture(t: &Texture, p: &Vector3<f64>) -> f64 {
    match *t {
        Texture::Plain => 1.0,
        Texture::Noise { freq, amp } => {
            let n =
                value_noise(p * freq as f64) * 0.65 + value_noise(p * (freq as f64 * 2.7)) * 0.35;
            1.0 + amp as f64 * (2.0 * n - 1.0)
        }
        Texture::Checker { cell, amp } => {
            let c = cell as f64;
            let s = (p.x / c).floor() as i64 + (p.y / c).floor() as i64 + (p.z / c).floor() as i64;
            if s.rem_euclid(2) == 0 {
                1.0 + amp as f64
            } else {
                1.0 - amp as f64
            }
        }
        Texture::Grain { freq, amp } => {
            let warp = value_noise(Vector3::new(p.x * 8.0, p.y * 30.0, p.z * 8.0));
            let s = ((p.y * freq as f64) + 3.0 * warp).sin();
            1.0 + amp as f64 * s
        }
    }
}

fn hash3(x: i64, y: i64, z: i64) -> f64 {
    let mut h = (x as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15)
        ^ (y as u64).wrapping_mul(0xC2B2_AE3D_27D4_EB4F)
        ^ (z as u64).wrapping_mul(0x1656_67B1_9E37_79F9);
    h ^= h >> 31;
    h = h.wrapping_mul(0xBF58_476D_1CE4_E5B9);
    h ^= h >> 29;
    (h >> 11) as f64 / (1u64 << 53) as f64
}

/// Trilinear value noise in [0, 1].
fn value_noise(p: Vector3<f64>) -> f64 {
    let (fx, fy, fz) = (p.x.floor(), p.y.floor(), p.z.floor());
    let (ix, iy, iz) = (fx as i64, fy as i64, fz as i64);
    let s = |t: f64| t * t * (3.0 - 2.0 * t);
    let (tx, ty, tz) = (s(p.x - fx), s(p.y - fy), s(p.z - fz));
    let lerp = |a: f64, b: f64, t: f64| a + (b - a) * t;
    let mut v = [0.0; 2];
    for (k, vk) in v.iter_mut().enumerate() {
        let z = iz + k as i64;
        let a = lerp(hash3(ix, iy, z), hash3(ix + 1, iy, z), tx);
        let b = lerp(hash3(ix, iy + 1, z), hash3(ix + 1, iy + 1, z), tx);
        *vk = lerp(a, b, ty);
    }
    lerp(v[0], v[1], tz)
}

/// The wrist camera of the current hand pose.
pub fn wrist_camera(world: &SimWorld, size: u32) -> CameraSpec {
    CameraSpec {
        pose: world.tcp_pose() * crate::world::camera_in_ee(),
        fov_y: world.config.camera_fov_rad,
        width: size,
        height: size,
    }
}

/// The fixed third-person camera of the overview image.
pub fn overview_camera(width: u32, height: u32) -> CameraSpec {
    let eye = Vector3::new(0.88, -0.38, 0.36);
    let target = Vector3::new(0.5, 0.0, 0.04);
    CameraSpec {
        pose: crate::world::look_at(&eye, &target, &Vector3::new(0.0, 0.0, 1.0)),
        fov_y: 45f64.to_radians(),
        width,
        height,
    }
}

/// Encodes RGB8 pixels as the requested encoding.
pub fn encode(width: u32, height: u32, rgb: Vec<u8>, encoding: ImageEncoding) -> Image {
    let data = match encoding {
        ImageEncoding::Rgb8 => rgb,
        ImageEncoding::Png => encode_png(width, height, &rgb),
    };
    Image {
        width,
        height,
        encoding,
        data,
    }
}

pub fn encode_png(width: u32, height: u32, rgb: &[u8]) -> Vec<u8> {
    let mut out = Vec::new();
    {
        let mut enc = png::Encoder::new(&mut out, width, height);
        enc.set_color(png::ColorType::Rgb);
        enc.set_depth(png::BitDepth::Eight);
        enc.set_compression(png::Compression::Fast);
        let mut w = enc.write_header().expect("PNG header to a Vec cannot fail");
        w.write_image_data(rgb)
            .expect("PNG data to a Vec cannot fail");
    }
    out
}
