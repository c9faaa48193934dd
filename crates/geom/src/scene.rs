//! Scene files (`scenes/*.ron`): the table, the robot base, the objects with their roles and
//! shapes, the camera orbit, the grasp and start-pose specs. Units: metres, radians inside;
//! fields ending `_deg` are degrees. World frame: z up, table top at z = 0. `scenes/README.md`
//! documents every field.
//!
//! [`Scene::load`] validates: names, finite positive sizes, objects resting on (not off or under)
//! the table, no two objects overlapping, the goal within UR10 reach, every camera outside every
//! object and seeing the goal.

use anyhow::{anyhow, bail, Context, Result};
use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion, Vector3};
use parry3d_f64::query::{self, PointQuery};
use parry3d_f64::shape::{Ball, Cuboid, Cylinder, SharedShape, TriMesh, TriMeshFlags};
use serde::{Deserialize, Serialize};

use crate::camera::Camera;

/// Fixed-size arrays are tuples to serde (RON would want `(1, 2)`): scene files write lists
/// `[1, 2]`, read as a Vec and checked for length.
fn arr<'de, D: serde::Deserializer<'de>, const N: usize>(d: D) -> Result<[f64; N], D::Error> {
    let v: Vec<f64> = Deserialize::deserialize(d)?;
    v.try_into().map_err(|v: Vec<f64>| {
        serde::de::Error::custom(format!("expected a list of {N} numbers, got {}", v.len()))
    })
}
fn opt_arr<'de, D: serde::Deserializer<'de>, const N: usize>(
    d: D,
) -> Result<Option<[f64; N]>, D::Error> {
    let v: Option<Vec<f64>> = Deserialize::deserialize(d)?;
    v.map(|v| {
        v.try_into().map_err(|v: Vec<f64>| {
            serde::de::Error::custom(format!("expected a list of {N} numbers, got {}", v.len()))
        })
    })
    .transpose()
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum Role {
    Goal,
    Obstacle,
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub enum Shape {
    /// Full extents along the object's x, y, z (m).
    Box {
        #[serde(deserialize_with = "arr")]
        size: [f64; 3],
    },
    /// Axis along z; radius and full height (m).
    Cylinder {
        radius: f64,
        height: f64,
    },
    Sphere {
        radius: f64,
    },
    /// A Wavefront .obj (vertices `v`, faces `f`) from the scene's meshes folder, scaled, centred
    /// as written (its origin is the object's position).
    Mesh {
        path: String,
        scale: f64,
    },
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Object {
    pub name: String,
    pub role: Role,
    pub shape: Shape,
    /// Centre of the shape (m, world).
    #[serde(deserialize_with = "arr")]
    pub position: [f64; 3],
    #[serde(default)]
    pub yaw_deg: f64,
    /// Linear RGB in [0, 1].
    #[serde(deserialize_with = "arr")]
    pub colour: [f64; 3],
    /// The object it rests on (its lowest point on that object's top); default: the table.
    #[serde(default)]
    pub on: Option<String>,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Table {
    /// Extent along x and y (m); the top is at z = 0.
    #[serde(deserialize_with = "arr")]
    pub size: [f64; 2],
    /// Centre of the top (m).
    #[serde(deserialize_with = "arr")]
    pub center: [f64; 2],
    #[serde(default = "default_table_thickness")]
    pub thickness: f64,
    #[serde(deserialize_with = "arr")]
    pub colour: [f64; 3],
}
fn default_table_thickness() -> f64 {
    0.05
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Robot {
    /// Position of the UR10 base (DH frame 0) in the world (m).
    #[serde(deserialize_with = "arr")]
    pub position: [f64; 3],
    #[serde(default)]
    pub yaw_deg: f64,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Gripper {
    /// Finger opening (m): the finger points sit at ±width/2 across the grasp.
    pub width: f64,
    /// Radius the planner must keep from obstacles (m); starts keep it too.
    pub radius: f64,
    /// Flange to TCP along the tool z axis (m).
    pub tcp_offset: f64,
}
impl Default for Gripper {
    fn default() -> Self {
        Gripper {
            width: 0.09,
            radius: 0.07,
            tcp_offset: 0.15,
        }
    }
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CameraOrbit {
    pub count: usize,
    /// Distance from the orbit centre (m).
    pub radius: f64,
    /// Elevation rings above the table plane (degrees); views are spread over them.
    pub elevations_deg: Vec<f64>,
    pub width: usize,
    pub height: usize,
    /// Vertical field of view (degrees).
    pub fov_deg: f64,
    /// Orbit centre (m); default: the goal's centre.
    #[serde(default, deserialize_with = "opt_arr")]
    pub center: Option<[f64; 3]>,
    /// Ray sampling bounds for training (m).
    pub near: f64,
    pub far: f64,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub enum GraspSpec {
    /// Top-down across the goal's narrowest horizontal extent, the TCP `depth` below its top.
    Auto { depth: f64 },
    /// TCP position (m) and orientation quaternion [w, x, y, z] (tool z = approach direction).
    Explicit {
        #[serde(deserialize_with = "arr")]
        position: [f64; 3],
        #[serde(deserialize_with = "arr")]
        quat_wxyz: [f64; 4],
    },
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StartSpec {
    /// Starts whose straight segment to the grasp passes within the gripper radius of an obstacle.
    pub blocked: usize,
    pub unblocked: usize,
    pub seed: u64,
    /// Box the start positions are drawn from (m, world).
    #[serde(deserialize_with = "arr")]
    pub region_min: [f64; 3],
    #[serde(deserialize_with = "arr")]
    pub region_max: [f64; 3],
    /// Largest tilt of the start orientation from the grasp orientation (degrees).
    pub max_tilt_deg: f64,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Scene {
    pub name: String,
    pub table: Table,
    pub robot: Robot,
    #[serde(default)]
    pub gripper: Gripper,
    pub objects: Vec<Object>,
    pub cameras: CameraOrbit,
    pub grasp: GraspSpec,
    pub starts: StartSpec,
}

/// An object's collision shape and pose.
#[derive(Clone)]
pub struct Body {
    pub name: String,
    pub role: Role,
    pub shape: SharedShape,
    pub pose: Isometry3<f64>,
    /// The shape's pose for parry (cylinders are y-up in parry, z-up here).
    pub shape_pose: Isometry3<f64>,
}

impl Body {
    /// Signed distance: negative inside. Meshes take their sign from the winding number
    /// ([`winding_number`]), not from parry: parry's `project_point(.., solid = true)` on a
    /// `TriMesh` never reports a point as inside, so a closed mesh would read as hollow.
    pub fn distance_to_point(&self, p: &Point3<f64>) -> f64 {
        if let Some(mesh) = self.shape.as_trimesh() {
            let local = self.shape_pose.inverse_transform_point(p);
            let d = (mesh.project_local_point(&local, false).point - local).norm();
            return if mesh_contains(mesh, &local) { -d } else { d };
        }
        let proj = self.shape.project_point(&self.shape_pose, p, true);
        if proj.is_inside {
            let proj_b = self.shape.project_point(&self.shape_pose, p, false);
            -(proj_b.point - p).norm()
        } else {
            (proj.point - p).norm()
        }
    }
    pub fn contains(&self, p: &Point3<f64>) -> bool {
        match self.shape.as_trimesh() {
            Some(mesh) => mesh_contains(mesh, &self.shape_pose.inverse_transform_point(p)),
            None => self.shape.contains_point(&self.shape_pose, p),
        }
    }
    /// Some point on the body's surface.
    pub fn surface_point(&self) -> Point3<f64> {
        match self.shape.as_trimesh() {
            Some(mesh) => self.shape_pose * mesh.vertices()[0],
            None => {
                // A point outside (beyond the bounding box's corner) projected onto the shape.
                let a = self.shape.compute_local_aabb();
                let outside = self.shape_pose * (a.maxs + (a.maxs - a.mins));
                self.shape
                    .project_point(&self.shape_pose, &outside, false)
                    .point
            }
        }
    }
    pub fn aabb(&self) -> (Point3<f64>, Point3<f64>) {
        let a = self.shape.compute_aabb(&self.shape_pose);
        (a.mins, a.maxs)
    }
}

/// The generalised winding number of a triangle mesh about `p` (its local frame): the sum of
/// the triangles' signed solid angles over 4π (Van Oosterom and Strackee's formula). For a closed
/// mesh it is ±1 inside (the sign is the faces' orientation) and 0 outside; for a mesh with small
/// holes it degrades gracefully, which a ray-parity test does not.
pub fn winding_number(mesh: &TriMesh, p: &Point3<f64>) -> f64 {
    let v = mesh.vertices();
    let mut total = 0.0;
    for t in mesh.indices() {
        let (a, b, c) = (
            v[t[0] as usize] - p,
            v[t[1] as usize] - p,
            v[t[2] as usize] - p,
        );
        let (la, lb, lc) = (a.norm(), b.norm(), c.norm());
        let num = a.dot(&b.cross(&c));
        let den = la * lb * lc + a.dot(&b) * lc + b.dot(&c) * la + c.dot(&a) * lb;
        total += 2.0 * num.atan2(den);
    }
    total / (4.0 * std::f64::consts::PI)
}

/// Whether `p` (the mesh's local frame) is inside a closed mesh, whichever way its faces turn.
pub fn mesh_contains(mesh: &TriMesh, p: &Point3<f64>) -> bool {
    let a = mesh.local_aabb();
    (0..3).all(|k| p[k] >= a.mins[k] && p[k] <= a.maxs[k]) && winding_number(mesh, p).abs() > 0.5
}

/// Parses a Wavefront OBJ (v and f lines; polygons are fanned).
pub fn parse_obj(text: &str, scale: f64, what: &str) -> Result<TriMesh> {
    let mut verts = Vec::new();
    let mut faces = Vec::new();
    for (ln, line) in text.lines().enumerate() {
        let mut it = line.split_whitespace();
        match it.next() {
            Some("v") => {
                let c: Vec<f64> = it
                    .take(3)
                    .map(|s| s.parse::<f64>())
                    .collect::<Result<_, _>>()
                    .map_err(|e| anyhow!("{what}:{}: bad vertex: {e}", ln + 1))?;
                if c.len() != 3 || c.iter().any(|x| !x.is_finite()) {
                    bail!("{what}:{}: a vertex needs 3 finite coordinates", ln + 1);
                }
                verts.push(Point3::new(c[0] * scale, c[1] * scale, c[2] * scale));
            }
            Some("f") => {
                let idx: Vec<u32> = it
                    .map(|s| s.split('/').next().unwrap_or("").parse::<i64>())
                    .collect::<Result<Vec<_>, _>>()
                    .map_err(|e| anyhow!("{what}:{}: bad face: {e}", ln + 1))?
                    .into_iter()
                    .map(|i| if i < 0 { verts.len() as i64 + i } else { i - 1 })
                    .map(|i| {
                        if i < 0 || i as usize >= verts.len() {
                            u32::MAX
                        } else {
                            i as u32
                        }
                    })
                    .collect();
                if idx.len() < 3 || idx.contains(&u32::MAX) {
                    bail!(
                        "{what}:{}: a face needs 3 or more valid vertex indices",
                        ln + 1
                    );
                }
                for k in 1..idx.len() - 1 {
                    faces.push([idx[0], idx[k], idx[k + 1]]);
                }
            }
            _ => {}
        }
    }
    if faces.is_empty() {
        bail!("{what}: no faces");
    }
    TriMesh::with_flags(
        verts,
        faces,
        // No ORIENTED: inside/outside comes from the winding number, whatever the faces' turn.
        TriMeshFlags::MERGE_DUPLICATE_VERTICES,
    )
    .map_err(|e| anyhow!("{what}: invalid mesh: {e:?}"))
}

impl Scene {
    /// Parses and validates a scene. `mesh` reads a mesh file named in the scene.
    pub fn parse(text: &str, what: &str, mesh: &dyn Fn(&str) -> Result<String>) -> Result<Scene> {
        let scene: Scene = ron::Options::default()
            .with_default_extension(ron::extensions::Extensions::IMPLICIT_SOME)
            .from_str(text)
            .map_err(|e| {
                anyhow!(
                    "{what}:{}:{}: {}",
                    e.span.start.line,
                    e.span.start.col,
                    e.code
                )
            })?;
        scene.validate(what, mesh)?;
        Ok(scene)
    }

    pub fn goal(&self) -> &Object {
        self.objects
            .iter()
            .find(|o| o.role == Role::Goal)
            .expect("validated: one goal")
    }

    pub fn object_pose(o: &Object) -> Isometry3<f64> {
        Isometry3::from_parts(
            Translation3::new(o.position[0], o.position[1], o.position[2]),
            UnitQuaternion::from_axis_angle(&Vector3::z_axis(), o.yaw_deg.to_radians()),
        )
    }

    /// The robot's DH frame 0 in the world.
    pub fn robot_base(&self) -> Isometry3<f64> {
        let p = self.robot.position;
        Isometry3::from_parts(
            Translation3::new(p[0], p[1], p[2]),
            UnitQuaternion::from_axis_angle(&Vector3::z_axis(), self.robot.yaw_deg.to_radians()),
        )
    }

    pub fn bodies(&self, mesh: &dyn Fn(&str) -> Result<String>) -> Result<Vec<Body>> {
        self.objects
            .iter()
            .map(|o| {
                let pose = Scene::object_pose(o);
                let (shape, local) = match &o.shape {
                    Shape::Box { size } => (
                        SharedShape::new(Cuboid::new(
                            Vector3::new(size[0], size[1], size[2]) / 2.0,
                        )),
                        Isometry3::identity(),
                    ),
                    Shape::Sphere { radius } => {
                        (SharedShape::new(Ball::new(*radius)), Isometry3::identity())
                    }
                    Shape::Cylinder { radius, height } => (
                        SharedShape::new(Cylinder::new(height / 2.0, *radius)),
                        Isometry3::rotation(Vector3::x() * std::f64::consts::FRAC_PI_2),
                    ),
                    Shape::Mesh { path, scale } => {
                        let text = mesh(path)
                            .with_context(|| format!("object `{}`: mesh `{path}`", o.name))?;
                        (
                            SharedShape::new(parse_obj(&text, *scale, path)?),
                            Isometry3::identity(),
                        )
                    }
                };
                Ok(Body {
                    name: o.name.clone(),
                    role: o.role,
                    shape,
                    shape_pose: pose * local,
                    pose,
                })
            })
            .collect()
    }

    /// The table as a box whose top face is z = 0.
    pub fn table_body(&self) -> Body {
        let t = &self.table;
        let pose = Isometry3::translation(t.center[0], t.center[1], -t.thickness / 2.0);
        Body {
            name: "table".into(),
            role: Role::Obstacle,
            shape: SharedShape::new(Cuboid::new(Vector3::new(
                t.size[0] / 2.0,
                t.size[1] / 2.0,
                t.thickness / 2.0,
            ))),
            pose,
            shape_pose: pose,
        }
    }

    /// Orbit centre: the given one, or the goal's centre.
    pub fn orbit_center(&self) -> Point3<f64> {
        let c = self.cameras.center.unwrap_or(self.goal().position);
        Point3::new(c[0], c[1], c[2])
    }

    /// The cameras of the orbit: `count` views spread over the elevation rings, azimuths evenly
    /// spaced within each ring and staggered between rings.
    pub fn cameras(&self) -> Result<Vec<Camera>> {
        let o = &self.cameras;
        let rings = o.elevations_deg.len();
        let centre = self.orbit_center();
        let mut cams = Vec::with_capacity(o.count);
        for i in 0..o.count {
            let ring = i % rings;
            let k = i / rings;
            let per_ring = o.count / rings + usize::from(ring < o.count % rings);
            let az = 2.0 * std::f64::consts::PI * (k as f64 + 0.5 * ring as f64 / rings as f64)
                / per_ring as f64;
            let el = o.elevations_deg[ring].to_radians();
            let eye = centre
                + Vector3::new(el.cos() * az.cos(), el.cos() * az.sin(), el.sin()) * o.radius;
            cams.push(Camera::look_at(eye, centre, o.width, o.height, o.fov_deg)?);
        }
        Ok(cams)
    }

    /// Every object rests on the table top, or on the top of the object its `on` names, and
    /// stays on the table.
    fn validate_support(&self, what: &str, bodies: &[Body]) -> Result<()> {
        let (tx, ty) = (self.table.center, self.table.size);
        for (o, b) in self.objects.iter().zip(bodies) {
            let field = format!("objects.{}", b.name);
            let e = |msg: String| anyhow!("{what}: `{field}`: {msg}");
            let (lo, hi) = b.aabb();
            match &o.on {
                None => {
                    if lo.z < -1e-6 {
                        return Err(e(format!(
                            "reaches under the table top (lowest point z = {:.4} m)",
                            lo.z
                        )));
                    }
                    if lo.z > 1e-3 {
                        return Err(e(format!(
                            "floats {:.4} m above the table: its lowest point must rest at z = 0, or name what it rests on with `on`",
                            lo.z
                        )));
                    }
                }
                Some(under) => {
                    let Some(s) = bodies.iter().find(|s| &s.name == under) else {
                        let names: Vec<&str> = bodies.iter().map(|b| b.name.as_str()).collect();
                        return Err(e(format!(
                            "`on: \"{under}\"` names no object (objects: {})",
                            names.join(", ")
                        )));
                    };
                    if s.name == b.name {
                        return Err(e("cannot rest on itself".into()));
                    }
                    let (slo, shi) = s.aabb();
                    if (lo.z - shi.z).abs() > 1e-3 {
                        return Err(e(format!(
                            "does not rest on `{under}`: its lowest point is at z = {:.4} m, the top of `{under}` at z = {:.4} m",
                            lo.z, shi.z
                        )));
                    }
                    let (cx, cy) = ((lo.x + hi.x) / 2.0, (lo.y + hi.y) / 2.0);
                    if cx < slo.x || cx > shi.x || cy < slo.y || cy > shi.y {
                        return Err(e(format!(
                            "its centre [{cx:.3}, {cy:.3}] is not over `{under}` (x {:.3}..{:.3}, y {:.3}..{:.3}): it would fall",
                            slo.x, shi.x, slo.y, shi.y
                        )));
                    }
                }
            }
            if lo.x < tx[0] - ty[0] / 2.0
                || hi.x > tx[0] + ty[0] / 2.0
                || lo.y < tx[1] - ty[1] / 2.0
                || hi.y > tx[1] + ty[1] / 2.0
            {
                return Err(e("is (partly) off the table".into()));
            }
        }
        Ok(())
    }

    /// No two objects overlap or touch, except an object and the one it rests on (which touch).
    fn validate_separation(&self, what: &str, bodies: &[Body]) -> Result<()> {
        for i in 0..bodies.len() {
            for j in i + 1..bodies.len() {
                let (a, b) = (&bodies[i], &bodies[j]);
                let (oa, ob) = (&self.objects[i], &self.objects[j]);
                let supported =
                    oa.on.as_deref() == Some(&b.name) || ob.on.as_deref() == Some(&a.name);
                let d = query::distance(
                    &a.shape_pose,
                    a.shape.as_ref(),
                    &b.shape_pose,
                    b.shape.as_ref(),
                )
                .map_err(|_| anyhow!("{what}: cannot test `{}` against `{}`", a.name, b.name))?;
                // Surfaces apart can still mean one inside the other (a mesh is tested by its
                // triangles): when they do not cross, one is inside the other iff a point of
                // its surface is.
                let nested =
                    d > 0.0 && (b.contains(&a.surface_point()) || a.contains(&b.surface_point()));
                let overlap = if supported {
                    // Resting means touching, not sinking in: the upper one's lowest point is
                    // not below the support's top.
                    let (upper, lower) = if oa.on.as_deref() == Some(&b.name) {
                        (a, b)
                    } else {
                        (b, a)
                    };
                    nested || upper.aabb().0.z < lower.aabb().1.z - 1e-3
                } else {
                    nested || d < 1e-4
                };
                if overlap {
                    return Err(anyhow!(
                        "{what}: `objects`: `{}` and `{}` overlap or touch (distance {:.4} m)",
                        a.name,
                        b.name,
                        d
                    ));
                }
            }
        }
        Ok(())
    }

    fn validate(&self, what: &str, mesh: &dyn Fn(&str) -> Result<String>) -> Result<()> {
        let e = |field: &str, msg: String| anyhow!("{what}: `{field}`: {msg}");
        let finite = |field: &str, xs: &[f64]| -> Result<()> {
            if xs.iter().any(|x| !x.is_finite()) {
                return Err(e(field, format!("non-finite value in {xs:?}")));
            }
            Ok(())
        };
        finite("table.size", &self.table.size)?;
        finite("table.center", &self.table.center)?;
        if self.table.size.iter().any(|s| *s <= 0.0) || self.table.thickness <= 0.0 {
            return Err(e("table.size", "must be positive".into()));
        }
        finite("robot.position", &self.robot.position)?;
        let g = &self.gripper;
        if !(g.width > 0.0 && g.radius > 0.0 && g.tcp_offset >= 0.0)
            || ![g.width, g.radius, g.tcp_offset]
                .iter()
                .all(|x| x.is_finite())
        {
            return Err(e(
                "gripper",
                format!("width and radius must be positive, tcp_offset non-negative: {g:?}"),
            ));
        }
        let goals: Vec<&str> = self
            .objects
            .iter()
            .filter(|o| o.role == Role::Goal)
            .map(|o| o.name.as_str())
            .collect();
        if goals.len() != 1 {
            return Err(e(
                "objects",
                format!(
                    "exactly one object must have role Goal, found {} ({})",
                    goals.len(),
                    goals.join(", ")
                ),
            ));
        }
        for (i, o) in self.objects.iter().enumerate() {
            let f = format!("objects[{i}] ({})", o.name);
            if o.name.is_empty()
                || !o
                    .name
                    .chars()
                    .all(|c| c.is_ascii_alphanumeric() || c == '_' || c == '-')
            {
                return Err(e(
                    &f,
                    "name must be non-empty letters, digits, _ or -".into(),
                ));
            }
            if self.objects[..i].iter().any(|p| p.name == o.name) {
                return Err(e(&f, format!("duplicate object name `{}`", o.name)));
            }
            finite(&format!("{f}.position"), &o.position)?;
            finite(&format!("{f}.colour"), &o.colour)?;
            if !o.yaw_deg.is_finite() {
                return Err(e(&format!("{f}.yaw_deg"), "not finite".into()));
            }
            let dims: Vec<f64> = match &o.shape {
                Shape::Box { size } => size.to_vec(),
                Shape::Cylinder { radius, height } => vec![*radius, *height],
                Shape::Sphere { radius } => vec![*radius],
                Shape::Mesh { scale, .. } => vec![*scale],
            };
            if dims.iter().any(|d| !d.is_finite() || *d <= 1e-4) {
                return Err(e(
                    &format!("{f}.shape"),
                    format!("sizes must be finite and at least 0.1 mm: {:?}", o.shape),
                ));
            }
        }
        let bodies = self.bodies(mesh)?;
        self.validate_support(what, &bodies)?;
        self.validate_separation(what, &bodies)?;
        // Reach: the grasp must have an IK solution whose arm is clear of every obstacle.
        crate::grasp::grasp_for(self, &bodies)
            .map_err(|err| anyhow!("{what}: `grasp`: {err:#}"))?;
        // Cameras.
        let o = &self.cameras;
        if o.count == 0
            || o.elevations_deg.is_empty()
            || o.width == 0
            || o.height == 0
            || !(o.fov_deg > 1.0 && o.fov_deg < 170.0)
            || !(o.radius > 0.0)
        {
            return Err(e("cameras", "count, elevations, width, height must be non-empty/positive, fov_deg in (1, 170), radius positive".into()));
        }
        if !(o.near > 0.0 && o.far > o.near && o.far.is_finite()) {
            return Err(e(
                "cameras",
                format!("need 0 < near < far (near {}, far {})", o.near, o.far),
            ));
        }
        let goal_c = {
            let p = self.goal().position;
            Point3::new(p[0], p[1], p[2])
        };
        for (i, c) in self.cameras()?.iter().enumerate() {
            let p = c.position();
            if p.z <= 0.0 {
                return Err(e(
                    "cameras",
                    format!("camera {i} is at or below the table top (z = {:.3})", p.z),
                ));
            }
            if let Some(b) = bodies.iter().find(|b| b.contains(&p)) {
                return Err(e(
                    "cameras",
                    format!("camera {i} is inside object `{}`", b.name),
                ));
            }
            if !c.sees(&goal_c) {
                return Err(e(
                    "cameras",
                    format!("camera {i} does not see the goal `{}`", self.goal().name),
                ));
            }
        }
        let s = &self.starts;
        finite("starts.region_min", &s.region_min)?;
        finite("starts.region_max", &s.region_max)?;
        if (0..3).any(|k| s.region_min[k] >= s.region_max[k]) {
            return Err(e(
                "starts",
                "region_min must be below region_max on every axis".into(),
            ));
        }
        if s.blocked + s.unblocked == 0 {
            return Err(e("starts", "ask for at least one start".into()));
        }
        Ok(())
    }
}
