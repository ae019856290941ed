//! The rigid-body side of the surgery scene, on rapier3d: the tool's jaws (a kinematic body
//! that rolls about the needle's arc axis), its shaft (a kinematic body that only
//! translates), the suture needle (a dynamic body of capsules along its arc), the rigid bed
//! under the tissue and a surface collider that catches a dropped needle. The grasp is a fixed
//! joint between jaws and needle; it breaks (the needle is *dropped*) when the force or torque
//! it carries exceeds the grip limits.
//!
//! Units: mm, s, kg, so forces are mN. The tissue acts on the needle through forces computed
//! here from `tissue` each substep (pressing: a spring to the rest surface per needle sample;
//! inserted: lateral springs to the channel); rapier solves the grasp against them, and the
//! joint impulses give the grip load. Bodies never sleep. Nothing here renders or rewards.

use rapier3d::glamx::{DQuat, DVec3, Quat, Vec3};
use rapier3d::prelude::*;

use super::geometry::{
    NEEDLE_SAMPLES, NEEDLE_WIRE_RADIUS_MM, PAD_HALF_MM, SHAFT_LENGTH_MM, SHAFT_RADIUS_MM,
    TISSUE_THICKNESS_MM, WRIST_MM, arc_point_local, arc_tangent_local, grasp_phi, roll, sample_phi,
    shaft_dir,
};
use super::tissue::Channel;

/// Tuning of the physics and of the needle–tissue interaction.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PhysicsParams {
    /// Physics steps per control step.
    pub substeps: u32,
    /// Simulated time per control step, s.
    pub control_period_s: f64,
    /// Needle mass (heavier than a real needle, for a well-conditioned solve), kg.
    pub needle_mass_kg: f64,
    /// Gravity, mm/s² (downwards).
    pub gravity_mm_s2: f64,
    /// Tissue spring per needle sample pressed below the rest surface, mN/mm.
    pub contact_stiffness_mn_per_mm: f64,
    /// Channel spring per inserted needle sample, mN/mm.
    pub lateral_stiffness_mn_per_mm: f64,
    /// The grasp breaks above this force, mN.
    pub grip_force_limit_mn: f64,
    /// The grasp breaks above this torque (about the grasp point), mN·mm.
    pub grip_torque_limit_mn_mm: f64,
}

impl Default for PhysicsParams {
    fn default() -> Self {
        Self {
            substeps: 2,
            control_period_s: 0.1,
            needle_mass_kg: 1e-3,
            gravity_mm_s2: 9810.0,
            contact_stiffness_mn_per_mm: 300.0,
            lateral_stiffness_mn_per_mm: 400.0,
            grip_force_limit_mn: 1500.0,
            grip_torque_limit_mn_mm: 8000.0,
        }
    }
}

/// The commanded pose of the held needle: its arc centre and its roll about the arc axis
/// (world `y`). The jaws are at the grasp point of this pose.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Command {
    pub centre_mm: DVec3,
    pub roll_rad: f64,
}

impl Command {
    /// The grasp point (jaw body origin) of this pose.
    pub fn grasp_mm(&self) -> DVec3 {
        self.centre_mm + roll(self.roll_rad) * arc_point_local(grasp_phi())
    }

    fn lerp(&self, to: &Command, t: f64) -> Command {
        Command {
            centre_mm: self.centre_mm + (to.centre_mm - self.centre_mm) * t,
            roll_rad: self.roll_rad + (to.roll_rad - self.roll_rad) * t,
        }
    }
}

/// The needle's actual pose (from the physics).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NeedlePose {
    pub centre_mm: DVec3,
    pub rotation: DQuat,
}

impl NeedlePose {
    pub fn point(&self, phi: f64) -> DVec3 {
        self.centre_mm + self.rotation * arc_point_local(phi)
    }

    pub fn tangent(&self, phi: f64) -> DVec3 {
        self.rotation * arc_tangent_local(phi)
    }

    pub fn axis(&self) -> DVec3 {
        self.rotation * DVec3::Y
    }

    pub fn is_finite(&self) -> bool {
        self.centre_mm.is_finite() && self.rotation.is_finite()
    }
}

/// What one control step of physics did.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct PhysicsStep {
    pub max_grip_force_mn: f64,
    pub max_grip_torque_mn_mm: f64,
    /// The grasp broke during this step.
    pub dropped: bool,
    /// The physics produced a non-finite state.
    pub fault: bool,
}

const GROUP_TOOL: Group = Group::GROUP_1;
const GROUP_NEEDLE: Group = Group::GROUP_2;
const GROUP_BED: Group = Group::GROUP_3;
const GROUP_SURFACE: Group = Group::GROUP_4;

fn groups(memberships: Group, filter: Group) -> InteractionGroups {
    InteractionGroups::new(memberships, filter, InteractionTestMode::And)
}

fn f(v: DVec3) -> Vec3 {
    v.as_vec3()
}

fn pose(t: DVec3, r: DQuat) -> Pose {
    Pose::from_parts(f(t), r.as_quat())
}

/// Half extents of a jaw (along the needle tangent, across, along the normal), mm, and its
/// offset across the needle.
pub const JAW_HALF_MM: [f64; 3] = [1.4, 0.3, 0.9];
pub const JAW_OFFSET_MM: f64 = NEEDLE_WIRE_RADIUS_MM + 0.3;

/// The rapier world of one episode.
pub struct Scene {
    world: PhysicsWorld,
    params: PhysicsParams,
    jaws: RigidBodyHandle,
    shaft: RigidBodyHandle,
    needle: RigidBodyHandle,
    needle_colliders: Vec<ColliderHandle>,
    grasp: Option<ImpulseJointHandle>,
    poisoned: bool,
}

impl Scene {
    /// A fresh world with the needle held at `command`.
    pub fn new(params: PhysicsParams, command: Command) -> Scene {
        let mut world = PhysicsWorld {
            gravity: Vec3::new(0.0, 0.0, -(params.gravity_mm_s2 as f32)),
            ..PhysicsWorld::default()
        };
        world.integration_parameters.dt =
            (params.control_period_s / f64::from(params.substeps.max(1))) as f32;

        let bed_top = -TISSUE_THICKNESS_MM as f32;
        world.insert(
            RigidBodyBuilder::fixed().translation(Vec3::new(0.0, 0.0, bed_top - 1.0)),
            ColliderBuilder::cuboid(PAD_HALF_MM as f32, PAD_HALF_MM as f32, 1.0)
                .collision_groups(groups(GROUP_BED, GROUP_NEEDLE | GROUP_TOOL)),
        );
        // Catches the needle once dropped (the held needle passes: it is the tissue's job).
        world.insert(
            RigidBodyBuilder::fixed().translation(Vec3::new(0.0, 0.0, -1.0)),
            ColliderBuilder::cuboid(PAD_HALF_MM as f32, PAD_HALF_MM as f32, 1.0)
                .collision_groups(groups(GROUP_SURFACE, GROUP_NEEDLE)),
        );

        let rot = roll(command.roll_rad);
        let grasp = command.grasp_mm();
        let jaws = world.insert_body(
            RigidBodyBuilder::kinematic_position_based()
                .pose(pose(grasp, rot))
                .can_sleep(false),
        );
        let t = arc_tangent_local(grasp_phi());
        let normal = DVec3::Y.cross(t);
        let jaw_rot = DQuat::from_mat3(&rapier3d::glamx::DMat3::from_cols(t, DVec3::Y, normal));
        for side in [-1.0, 1.0] {
            let h = JAW_HALF_MM;
            world.insert_collider(
                ColliderBuilder::cuboid(h[0] as f32, h[1] as f32, h[2] as f32)
                    .position(pose(DVec3::Y * (side * JAW_OFFSET_MM), jaw_rot))
                    .collision_groups(groups(GROUP_TOOL, GROUP_NEEDLE))
                    .build(),
                Some(jaws),
            );
        }
        let shaft = world.insert_body(
            RigidBodyBuilder::kinematic_position_based()
                .translation(f(grasp))
                .can_sleep(false),
        );
        let d = shaft_dir();
        world.insert_collider(
            ColliderBuilder::capsule_from_endpoints(
                f(d * WRIST_MM),
                f(d * (WRIST_MM + SHAFT_LENGTH_MM)),
                SHAFT_RADIUS_MM as f32,
            )
            .collision_groups(groups(GROUP_TOOL, GROUP_NEEDLE))
            .build(),
            Some(shaft),
        );

        let mass = params.needle_mass_kg as f32;
        let r2 = (super::geometry::NEEDLE_RADIUS_MM * super::geometry::NEEDLE_RADIUS_MM) as f32;
        let needle = world.insert_body(
            RigidBodyBuilder::dynamic()
                .pose(pose(command.centre_mm, rot))
                .additional_mass_properties(MassProperties::new(
                    Vec3::ZERO,
                    mass,
                    Vec3::new(0.5, 1.0, 0.5) * (mass * r2),
                ))
                .can_sleep(false),
        );
        let mut needle_colliders = Vec::with_capacity(NEEDLE_SAMPLES - 1);
        for k in 0..NEEDLE_SAMPLES - 1 {
            let a = arc_point_local(sample_phi(k));
            let b = arc_point_local(sample_phi(k + 1));
            needle_colliders.push(
                world.insert_collider(
                    ColliderBuilder::capsule_from_endpoints(
                        f(a),
                        f(b),
                        NEEDLE_WIRE_RADIUS_MM as f32,
                    )
                    .density(0.0)
                    .collision_groups(groups(GROUP_NEEDLE, GROUP_BED | GROUP_TOOL))
                    .build(),
                    Some(needle),
                ),
            );
        }
        let joint = FixedJointBuilder::new()
            .local_frame1(Pose::IDENTITY)
            .local_frame2(Pose::from_parts(
                f(arc_point_local(grasp_phi())),
                Quat::IDENTITY,
            ))
            .contacts_enabled(false);
        let grasp_joint = world.insert_impulse_joint(jaws, needle, joint);
        Scene {
            world,
            params,
            jaws,
            shaft,
            needle,
            needle_colliders,
            grasp: Some(grasp_joint),
            poisoned: false,
        }
    }

    pub fn grasped(&self) -> bool {
        self.grasp.is_some()
    }

    /// The needle's pose now.
    pub fn needle_pose(&self) -> NeedlePose {
        match self.world.bodies.get(self.needle) {
            Some(b) => {
                let p = b.position();
                NeedlePose {
                    centre_mm: p.translation.as_dvec3(),
                    rotation: p.rotation.as_dquat(),
                }
            }
            None => NeedlePose {
                centre_mm: DVec3::splat(f64::NAN),
                rotation: DQuat::IDENTITY,
            },
        }
    }

    /// The jaws' pose now (grasp point, rotation).
    pub fn jaws_pose(&self) -> (DVec3, DQuat) {
        match self.world.bodies.get(self.jaws) {
            Some(b) => {
                let p = b.position();
                (p.translation.as_dvec3(), p.rotation.as_dquat())
            }
            None => (DVec3::ZERO, DQuat::IDENTITY),
        }
    }

    /// Makes the next step produce a non-finite needle state (for tests of the fault path).
    pub fn poison(&mut self) {
        self.poisoned = true;
    }

    /// Forces of the tissue on the held needle at its current pose.
    fn apply_tissue_forces(&mut self, channel: Option<&Channel>) {
        let pose = self.needle_pose();
        let p = self.params;
        let Some(body) = self.world.bodies.get_mut(self.needle) else {
            return;
        };
        body.reset_forces(true);
        body.reset_torques(true);
        if self.grasp.is_none() {
            return;
        }
        for k in 0..NEEDLE_SAMPLES {
            let x = pose.point(sample_phi(k));
            if x.z >= 0.0 || x.x.abs() > PAD_HALF_MM || x.y.abs() > PAD_HALF_MM {
                continue;
            }
            let force = match channel {
                Some(ch) => -ch.deviation(x) * p.lateral_stiffness_mn_per_mm,
                None => DVec3::new(0.0, 0.0, -x.z * p.contact_stiffness_mn_per_mm),
            };
            body.add_force_at_point(f(force), f(x), true);
        }
    }

    /// Moves the jaws from `from` to `to` over one control step, under the tissue forces.
    pub fn advance(
        &mut self,
        from: Command,
        to: Command,
        channel: Option<&Channel>,
    ) -> PhysicsStep {
        let mut out = PhysicsStep::default();
        let n = self.params.substeps.max(1);
        let sub_dt = f64::from(self.world.integration_parameters.dt)
            / self
                .world
                .integration_parameters
                .num_solver_iterations
                .max(1) as f64;
        for s in 1..=n {
            let cmd = from.lerp(&to, f64::from(s) / f64::from(n));
            let grasp = cmd.grasp_mm();
            if let Some(b) = self.world.bodies.get_mut(self.jaws) {
                b.set_next_kinematic_position(pose(grasp, roll(cmd.roll_rad)));
            }
            if let Some(b) = self.world.bodies.get_mut(self.shaft) {
                b.set_next_kinematic_position(pose(grasp, DQuat::IDENTITY));
            }
            self.apply_tissue_forces(channel);
            if self.poisoned {
                self.poisoned = false;
                if let Some(b) = self.world.bodies.get_mut(self.needle) {
                    b.set_linvel(Vec3::splat(f32::NAN), true);
                }
            }
            self.world.step();
            if !self.world.quarantine().is_empty() || !self.needle_pose().is_finite() {
                out.fault = true;
                return out;
            }
            if let Some(j) = self.grasp.and_then(|h| self.world.impulse_joints.get(h)) {
                let i = j.impulses;
                let force =
                    (f64::from(i[0]).powi(2) + f64::from(i[1]).powi(2) + f64::from(i[2]).powi(2))
                        .sqrt()
                        / sub_dt;
                let torque =
                    (f64::from(i[3]).powi(2) + f64::from(i[4]).powi(2) + f64::from(i[5]).powi(2))
                        .sqrt()
                        / sub_dt;
                out.max_grip_force_mn = out.max_grip_force_mn.max(force);
                out.max_grip_torque_mn_mm = out.max_grip_torque_mn_mm.max(torque);
                if force > self.params.grip_force_limit_mn
                    || torque > self.params.grip_torque_limit_mn_mm
                {
                    self.release();
                    out.dropped = true;
                }
            }
        }
        out
    }

    /// Opens the grasp: the needle falls and lands on the tissue surface.
    fn release(&mut self) {
        if let Some(handle) = self.grasp.take() {
            self.world.remove_impulse_joint(handle);
        }
        for &c in &self.needle_colliders {
            if let Some(c) = self.world.colliders.get_mut(c) {
                c.set_collision_groups(groups(
                    GROUP_NEEDLE,
                    GROUP_BED | GROUP_TOOL | GROUP_SURFACE,
                ));
            }
        }
        if let Some(b) = self.world.bodies.get_mut(self.needle) {
            b.reset_forces(true);
            b.reset_torques(true);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn start() -> Command {
        Command {
            centre_mm: DVec3::new(0.0, 0.0, 10.0),
            roll_rad: 0.6,
        }
    }

    #[test]
    fn held_needle_follows_the_jaws_and_the_grip_carries_its_weight() {
        let mut s = Scene::new(PhysicsParams::default(), start());
        let mut from = start();
        for _ in 0..10 {
            let to = Command {
                centre_mm: from.centre_mm + DVec3::new(1.0, 0.0, 0.0),
                roll_rad: from.roll_rad + 0.05,
            };
            let step = s.advance(from, to, None);
            assert!(!step.fault && !step.dropped);
            from = to;
        }
        let pose = s.needle_pose();
        assert!(
            (pose.centre_mm - from.centre_mm).length() < 0.05,
            "{pose:?} vs {from:?}"
        );
        let step = s.advance(from, from, None);
        let weight = 1e-3 * 9810.0;
        assert!(
            (step.max_grip_force_mn - weight).abs() < 0.05 * weight,
            "{step:?}"
        );
    }

    #[test]
    fn overload_drops_the_needle() {
        let mut s = Scene::new(PhysicsParams::default(), start());
        let mut from = start();
        let mut dropped = false;
        // Push the whole needle flat into the tissue.
        for _ in 0..20 {
            let to = Command {
                centre_mm: from.centre_mm - DVec3::new(0.0, 0.0, 1.0),
                roll_rad: from.roll_rad,
            };
            let step = s.advance(from, to, None);
            dropped |= step.dropped;
            from = to;
        }
        assert!(dropped && !s.grasped());
        let z0 = s.needle_pose().centre_mm.z;
        for _ in 0..3 {
            s.advance(from, from, None);
        }
        assert!(s.needle_pose().is_finite());
        assert!(s.needle_pose().centre_mm.z.is_finite() && z0.is_finite());
    }

    #[test]
    fn poison_is_reported_as_a_fault() {
        let mut s = Scene::new(PhysicsParams::default(), start());
        s.poison();
        assert!(s.advance(start(), start(), None).fault);
    }
}
