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
/// Screen tiles for binning colliders (pixels per side).
const TILE: usize = 8;

/// Which colliders can be seen in each screen tile: every collider's world AABB projected into
/// the image. A primary ray then tests only the few colliders of its tile instead of walking
/// the whole scene's BVH.
struct Bins<'a> {
    colliders: Vec<&'a Collider>,
    tiles_x: usize,
    tiles: Vec<Vec<u16>>,
}

fn bin_colliders<'a>(set: &'a ColliderSet, cam: &CameraSpec, f: f64) -> Bins<'a> {
    let (w, h) = (cam.width as usize, cam.height as usize);
    let (tiles_x, tiles_y) = (w.div_ceil(TILE), h.div_ceil(TILE));
    let mut tiles = vec![Vec::new(); tiles_x * tiles_y];
    let mut colliders = Vec::new();
    let inv = cam.pose.inverse();
    for (_, c) in set.iter() {
        if !c.is_enabled() {
            continue;
        }
        let aabb = c.compute_aabb();
        let (lo, hi) = (from_rvec(aabb.mins), from_rvec(aabb.maxs));
        let (mut x0, mut y0, mut x1, mut y1) = (f64::MAX, f64::MAX, f64::MIN, f64::MIN);
        let mut behind = false;
        for k in 0..8 {
            let corner = Vector3::new(
                if k & 1 == 0 { lo.x } else { hi.x },
                if k & 2 == 0 { lo.y } else { hi.y },
                if k & 4 == 0 { lo.z } else { hi.z },
            );
            let p = inv * nalgebra::Point3::from(corner);
            if p.z <= 1e-3 {
                behind = true;
                break;
            }
            let (u, v) = (
                p.x / p.z * f + w as f64 / 2.0,
                p.y / p.z * f + h as f64 / 2.0,
            );
            x0 = x0.min(u);
            x1 = x1.max(u);
            y0 = y0.min(v);
            y1 = y1.max(v);
        }
        let (tx0, tx1, ty0, ty1) = if behind {
            (0, tiles_x - 1, 0, tiles_y - 1)
        } else {
            if x1 < 0.0 || y1 < 0.0 || x0 > w as f64 || y0 > h as f64 {
                continue;
            }
            let t = |v: f64, n: usize| ((v.max(0.0) as usize) / TILE).min(n - 1);
            (
                t(x0 - 1.0, tiles_x),
                t(x1 + 1.0, tiles_x),
                t(y0 - 1.0, tiles_y),
                t(y1 + 1.0, tiles_y),
            )
        };
        let idx = colliders.len() as u16;
        colliders.push(c);
        for ty in ty0..=ty1 {
            for tx in tx0..=tx1 {
                tiles[ty * tiles_x + tx].push(idx);
            }
        }
    }
    Bins {
        colliders,
        tiles_x,
        tiles,
    }
}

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
    let bins = bin_colliders(colliders, cam, f);
    let materials = &world.materials;
    let light = world.lighting;
    let noise_seed = world
        .seed
        .wrapping_mul(0x9E37_79B9_7F4A_7C15)
        .wrapping_add(world.steps);
    rgb.par_chunks_mut(w * 3 * ROWS_PER_TASK)
        .enumerate()
        .for_each(|(chunk, buf)| {
            // Shadow rays go through the query pipeline, which borrows a dispatcher that is
            // not `Sync`: one per task.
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
                    let tile = &bins.tiles[(y / TILE) * bins.tiles_x + x / TILE];
                    let hit = first_hit(&bins.colliders, tile, &origin, &dir);
                    let mut c = match hit {
                        Some((col, hit)) => shade(&qp, col, &hit, materials, &light, &origin, &dir),
                        None => background(&dir),
                    };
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

/// Depth along the optical axis per pixel, metres, row-major and aligned with [`render`]'s
/// pixels; 0 where a ray hits nothing within 5 m. What a wrist RGB-D camera reports (without
/// its noise or holes).
pub fn render_depth(world: &SimWorld, cam: &CameraSpec) -> Vec<f32> {
    cast_primary(world, cam, |_, hit, cos| {
        (f64::from(hit.time_of_impact) * cos) as f32
    })
}

/// The index (in `world.objects`) of the object each pixel sees, `None` for the robot, its
/// held object's colliders excepted, and for nothing: ground truth, for the judge and the
/// tests.
pub fn render_objects(world: &SimWorld, cam: &CameraSpec) -> Vec<Option<usize>> {
    let bodies = &world.phys.bodies;
    cast_primary(world, cam, |c, _, _| {
        let body = c.parent()?;
        let id = bodies[body].user_data;
        (id != u128::MAX).then_some(id as usize)
    })
}

/// One primary ray per pixel, row-major; `value` maps the nearest hit (its collider, the
/// intersection and the cosine of the ray to the optical axis) to the pixel's value, which
/// stays `T::default()` where nothing is hit.
fn cast_primary<T, F>(world: &SimWorld, cam: &CameraSpec, value: F) -> Vec<T>
where
    T: Default + Clone + Send,
    F: Fn(&Collider, &RayIntersection, f64) -> T + Sync,
{
    let (w, h) = (cam.width as usize, cam.height as usize);
    let mut out = vec![T::default(); w * h];
    let f = (h as f64 / 2.0) / (cam.fov_y / 2.0).tan();
    let origin = cam.pose.translation.vector;
    let rot = cam.pose.rotation;
    let bins = bin_colliders(&world.phys.colliders, cam, f);
    out.par_chunks_mut(w * ROWS_PER_TASK)
        .enumerate()
        .for_each(|(chunk, buf)| {
            for (r, row) in buf.chunks_mut(w).enumerate() {
                let y = chunk * ROWS_PER_TASK + r;
                for (x, px) in row.iter_mut().enumerate() {
                    let d_cam = Vector3::new(
                        x as f64 + 0.5 - w as f64 / 2.0,
                        y as f64 + 0.5 - h as f64 / 2.0,
                        f,
                    )
                    .normalize();
                    let tile = &bins.tiles[(y / TILE) * bins.tiles_x + x / TILE];
                    if let Some((c, hit)) =
                        first_hit(&bins.colliders, tile, &origin, &(rot * d_cam))
                    {
                        *px = value(c, &hit, d_cam.z);
                    }
                }
            }
        });
    out
}

/// The nearest of the tile's colliders along the ray.
fn first_hit<'a>(
    colliders: &[&'a Collider],
    candidates: &[u16],
    origin: &Vector3<f64>,
    dir: &Vector3<f64>,
) -> Option<(&'a Collider, RayIntersection)> {
    let ray = Ray::new(to_rvec(origin), to_rvec(dir));
    let mut best = None;
    let mut max_toi = 5.0f32;
    for &i in candidates {
        let c = colliders[i as usize];
        let shape = c.shape();
        // Closed forms for the two shapes scenes are made of: parry's generic casts (GJK for
        // cylinders) cost several times more per ray.
        let hit = if let Some(b) = shape.as_cuboid() {
            ray_cuboid(c.position(), b.half_extents, &ray, max_toi)
        } else if let Some(cyl) = shape.as_cylinder() {
            ray_cylinder(c.position(), cyl.half_height, cyl.radius, &ray, max_toi)
        } else {
            shape.cast_ray_and_get_normal(c.position(), &ray, max_toi, true)
        };
        if let Some(hit) = hit {
            max_toi = hit.time_of_impact;
            best = Some((c, hit));
        }
    }
    best
}

/// A ray against a box (slab test in the box's frame), entering face normal.
fn ray_cuboid(
    pose: &rapier3d::math::Pose,
    half: rapier3d::math::Vector,
    ray: &Ray,
    max_toi: f32,
) -> Option<RayIntersection> {
    let o = pose.inverse_transform_point(ray.origin);
    let d = pose.inverse_transform_vector(ray.dir);
    let (o, d, h) = (o.to_array(), d.to_array(), half.to_array());
    let (mut t0, mut t1) = (0.0f32, max_toi);
    let mut axis = 0usize;
    let mut sign = 0.0f32;
    for k in 0..3 {
        if d[k].abs() < 1e-12 {
            if o[k].abs() > h[k] {
                return None;
            }
            continue;
        }
        let inv = 1.0 / d[k];
        let (mut near, mut far) = ((-h[k] - o[k]) * inv, (h[k] - o[k]) * inv);
        let mut s = -1.0;
        if near > far {
            std::mem::swap(&mut near, &mut far);
            s = 1.0;
        }
        if near > t0 {
            t0 = near;
            axis = k;
            sign = s;
        }
        t1 = t1.min(far);
        if t0 > t1 {
            return None;
        }
    }
    if sign == 0.0 {
        return None; // The ray starts inside the box: the camera never is.
    }
    let mut n = [0.0f32; 3];
    n[axis] = sign;
    Some(RayIntersection::new(
        t0,
        pose.rotation * rapier3d::math::Vector::from_array(n),
        rapier3d::parry::shape::FeatureId::Unknown,
    ))
}

/// A ray against a capped cylinder along its local y axis (parry's convention), closed form.
fn ray_cylinder(
    pose: &rapier3d::math::Pose,
    half_height: f32,
    radius: f32,
    ray: &Ray,
    max_toi: f32,
) -> Option<RayIntersection> {
    let o = pose.inverse_transform_point(ray.origin);
    let d = pose.inverse_transform_vector(ray.dir);
    let mut best: Option<(f32, rapier3d::math::Vector)> = None;
    let mut consider = |t: f32, n: rapier3d::math::Vector| {
        if t >= 0.0 && t <= max_toi && best.is_none_or(|(bt, _)| t < bt) {
            best = Some((t, n));
        }
    };
    // Side: (ox + t dx)^2 + (oz + t dz)^2 = r^2, with |y| <= h.
    let a = d.x * d.x + d.z * d.z;
    if a > 1e-12 {
        let b = o.x * d.x + o.z * d.z;
        let c = o.x * o.x + o.z * o.z - radius * radius;
        let disc = b * b - a * c;
        if disc >= 0.0 {
            let t = (-b - disc.sqrt()) / a;
            let y = o.y + t * d.y;
            if y.abs() <= half_height {
                let p = o + d * t;
                consider(t, rapier3d::math::Vector::new(p.x, 0.0, p.z) / radius);
            }
        }
    }
    // Caps: y = ±h, with x^2 + z^2 <= r^2.
    if d.y.abs() > 1e-12 {
        for s in [1.0f32, -1.0] {
            let t = (s * half_height - o.y) / d.y;
            let p = o + d * t;
            if p.x * p.x + p.z * p.z <= radius * radius {
                consider(t, rapier3d::math::Vector::new(0.0, s, 0.0));
            }
        }
    }
    best.map(|(t, n)| {
        RayIntersection::new(
            t,
            pose.rotation * n,
            rapier3d::parry::shape::FeatureId::Unknown,
        )
    })
}

fn shade(
    qp: &QueryPipeline<'_>,
    collider: &Collider,
    hit: &RayIntersection,
    materials: &[Material],
    light: &crate::world::Lighting,
    origin: &Vector3<f64>,
    dir: &Vector3<f64>,
) -> [f64; 3] {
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
