/* The team's 1 kHz tick in C: what `TeamStack.step` (team.py, the reference, with the math)
 * does between the robots' generated calls, and those calls, in one call from Python.
 *
 * Why. Each robot's filter, feet and whole-body QP were already generated C, but the Python
 * between them (building states, COM velocities, mounts, references, the force observer, the
 * targets, a dozen numpy calls per robot) cost more than the C itself: ~85 µs of glue a tick
 * for the pair. Here the glue is plain loops on the robots' own arrays, and the generated
 * functions are called through pointers, so robots of different libraries (an A1 beside a
 * Go1) share one tick.
 *
 * A tick has three phases, split where the layers that stay in Python (the planner, the MPC)
 * read or write:
 *   sc_team_estimate: sensed contacts, each filter's update, the rods fused into the filters,
 *                     the states, their terms, COM velocities and rod mounts;
 *   sc_team_feet:     velocity and COM references from the plan, the force observer and its
 *                     lean, the feet's footholds;
 *   sc_team_mpc_inputs: the MPC's initial state, rotations, foot horizon and reference (on
 *                     the MPC's ticks, after sc_team_feet);
 *   sc_team_control:  the rods' forces from the MPC's multipliers, swing targets, the COM
 *                     acceleration the MPC's forces imply, and each whole-body QP.
 * sc_team_tick runs all three (a tick on which neither the planner nor the MPC is due).
 * Matrices: the filter's R and P row-major, the terms' column-major (as generated).
 */
#include <math.h>
#include <stddef.h>

typedef int (*sc_call_fn)(void *io);
typedef int (*sc_terms_fn)(const double *q, const double *v, double *D, double *H, double *p_feet,
                           double *J_feet, double *Jdot_v_feet, double *c, double *J_c,
                           double *Jdot_v_c, double *R);
typedef double (*sc_fuse_fn)(double *xa, const double *Pa, const double *Ra, const double *ma, double *xb,
                             const double *Pb, const double *Rb, const double *mb, double length,
                             double sigma);
typedef void (*sc_sense_fn)(void *legs, double t, const double *foot_force);
typedef void (*sc_feet_fn)(void *legs, double t, const double *in, double yaw);
typedef void (*sc_swing_fn)(const void *legs, double t, double *pos, double *vel, double *acc);
typedef void (*sc_horizon_fn)(const void *legs, double t, double dt, int n, const double *feet_now,
                              double *feet, double *contacts);

typedef struct {
  /* the robot's generated functions and the state they work on */
  sc_call_fn kf_update;
  void *kf_io;
  sc_terms_fn terms;
  sc_sense_fn legs_sense;
  sc_feet_fn legs_update;
  sc_swing_fn legs_swing;
  sc_horizon_fn legs_horizon;
  void *legs;
  sc_call_fn wbc;
  void *wbc_io;
  /* the filter: its inputs [38] (joint q, joint v, gyro, accelerometer, quaternion x y z w:
   * written by the caller; contact: here), state x [21], P [21 x 21], attitude R [9], q [4] */
  double *kf_in, *x, *P;
  const double *R_kf, *quat;
  const double *foot_force; /* [4] [N], NULL: contacts from the schedule */
  int skip_update;          /* this state was integrated already: no filter update */
  /* the estimate (q [19], v [18], model layout) and its terms (the generated terms' outputs) */
  double *q, *v, *D, *H, *p_feet, *J_feet, *Jdot_v_feet, *c, *J_c, *Jdot_v_c, *R;
  double *com_vel;          /* [3] J_c v [m/s] */
  const double *contact;    /* [4] the feet's sensed contact (legs_sense writes it) */
  double *legs_in;          /* [27] feet, COM, COM velocity, v_ref, COM error, lean */
  double *targets;          /* [36] swing feet position, velocity, acceleration */
  double *horizon;          /* [16 N] the feet's MPC horizon: feet [N x 12], contacts [N x 4] */
  double *c_ddot;           /* [3] the WBC's COM acceleration target [m/s^2] */
  const double *tau, *forces_out; /* [12] the WBC's outputs */
  double *applied;          /* [12] the ground forces of the last tick [N] (the observer's) */
  double *observed;         /* [3] the observer's F_ext, world [N] */
  const double *rod_mount;  /* [3] the rod's mount, trunk frame from the base [m] */
  const double *mount_com;  /* [3] the same from the COM (the SRB model's) [m] */
  double mass, gravity, com_height, observer_gain; /* [kg], [m/s^2], [m], dt/tau */
  double friction_min;      /* the floor's lowest friction (<= 0: off): a foot whose last ground
                             * force leaned beyond it may have slipped, and the filter drops its contact */
  int status;               /* the last WBC's status (0 solved) */
} sc_robot;

/* 1 if the ground force f [3] stays in the Coulomb cone of the floor's lowest friction mu
 * (|f_xy| <= mu f_z, so the foot cannot have slipped) or mu is 0 (off), else 0
 * (estimation.within_friction) */
static double within_friction(const double *f, double mu) {
  return !(mu > 0.0) || hypot(f[0], f[1]) <= mu * f[2] ? 1.0 : 0.0;
}

typedef struct {
  int n;
  sc_robot *robot;
  int n_rods;
  const int *rod_ends;      /* [2 n_rods] agents i, j */
  const double *rod_length; /* [n_rods] [m] */
  double rod_sigma;         /* [m] the rod as a measurement */
  sc_fuse_fn fuse;          /* NULL: the rods are not fused into the filters */
  double *mounts;           /* [3n] estimated mounts, world [m] */
  const double *phi, *u;    /* [2n] the plan the robots track [m], its velocity [m/s] */
  double *ref, *v_des;      /* [3n] COM references [m], desired velocities [m/s] */
  const double *f_des, *lam; /* [12n] the MPC's ground forces [N], [n_rods] multipliers */
  double *rod_force;        /* [3n] each robot's force from the rods, world [N] */
  double lean_max, deadband; /* disturbance.LEAN_MAX [m], DEADBAND [N] */
} sc_team;

/* Returns 0, or -(1 + 2i) if robot i's filter update failed, -(2 + 2i) if its terms did. */
int sc_team_estimate(sc_team *T, double t) {
  int i, j, k;
  for (i = 0; i < T->n; ++i) {
    sc_robot *r = &T->robot[i];
    r->legs_sense(r->legs, t, r->foot_force);
    for (k = 0; k < 4; ++k) r->kf_in[34 + k] = r->contact[k] * within_friction(r->applied + 3 * k, r->friction_min);
    if (!r->skip_update && r->kf_update(r->kf_io) != 0) return -(1 + 2 * i);
  }
  if (T->fuse)
    for (k = 0; k < T->n_rods; ++k) {
      sc_robot *a = &T->robot[T->rod_ends[2 * k]], *b = &T->robot[T->rod_ends[2 * k + 1]];
      T->fuse(a->x, a->P, a->R_kf, a->rod_mount, b->x, b->P, b->R_kf, b->rod_mount, T->rod_length[k],
              T->rod_sigma);
    }
  for (i = 0; i < T->n; ++i) {
    sc_robot *r = &T->robot[i];
    double *q = r->q, *v = r->v, *m = T->mounts + 3 * i;
    const double *in = r->kf_in, *R = r->R_kf;
    for (k = 0; k < 3; ++k) q[k] = r->x[k];
    for (k = 0; k < 4; ++k) q[3 + k] = r->quat[k];
    for (k = 0; k < 12; ++k) { q[7 + k] = in[k]; v[6 + k] = in[12 + k]; }
    for (k = 0; k < 3; ++k) { /* base frame: R^T times the world velocity */
      v[k] = R[k] * r->x[3] + R[3 + k] * r->x[4] + R[6 + k] * r->x[5];
      v[3 + k] = in[24 + k];
    }
    if (r->terms(q, v, r->D, r->H, r->p_feet, r->J_feet, r->Jdot_v_feet, r->c, r->J_c, r->Jdot_v_c,
                 r->R) != 0)
      return -(2 + 2 * i);
    for (k = 0; k < 3; ++k) {
      double s = 0.0;
      for (j = 0; j < 18; ++j) s += r->J_c[k + 3 * j] * v[j];
      r->com_vel[k] = s;
      m[k] = q[k] + (r->R[k] * r->rod_mount[0] + r->R[k + 3] * r->rod_mount[1] + r->R[k + 6] * r->rod_mount[2]);
    }
  }
  return 0;
}

void sc_team_feet(sc_team *T, double t) {
  int i, k;
  for (i = 0; i < T->n; ++i) {
    sc_robot *r = &T->robot[i];
    double *ref = T->ref + 3 * i, *v_des = T->v_des + 3 * i, *in = r->legs_in, *F = r->observed;
    const double *R = r->R, *acc = r->kf_in + 27;
    double magnitude, length;
    v_des[0] = T->u[2 * i];
    v_des[1] = T->u[2 * i + 1];
    v_des[2] = 0.0;
    ref[0] = T->phi[2 * i] - r->mount_com[0];
    ref[1] = T->phi[2 * i + 1] - r->mount_com[1];
    ref[2] = r->com_height;
    for (k = 0; k < 3; ++k) { /* the observer: F += (dt/tau) (m R a_imu - sum f - F) */
      const double measured = r->mass * (R[k] * acc[0] + R[k + 3] * acc[1] + R[k + 6] * acc[2])
                              - (r->applied[k] + r->applied[3 + k] + r->applied[6 + k] + r->applied[9 + k]);
      F[k] += r->observer_gain * (measured - F[k]);
    }
    for (k = 0; k < 12; ++k) in[k] = r->p_feet[k];
    for (k = 0; k < 3; ++k) {
      in[12 + k] = r->c[k];
      in[15 + k] = r->com_vel[k];
      in[18 + k] = v_des[k];
      in[21 + k] = r->c[k] - ref[k];
      in[24 + k] = 0.0;
    }
    magnitude = hypot(F[0], F[1]); /* the lean (disturbance.lean; a NaN force leans NaN, as there) */
    if (!(magnitude <= T->deadband)) {
      length = (magnitude - T->deadband) * r->com_height / (r->mass * r->gravity);
      if (length > T->lean_max) length = T->lean_max;
      in[24] = F[0] * (length / magnitude);
      in[25] = F[1] * (length / magnitude);
    }
    r->legs_update(r->legs, t, in, atan2(R[1], R[0]));
  }
}

/* The MPC's inputs (TeamStack._mpc_inputs, the reference): x0 [12n] = per robot (c, c_dot, 0,
 * omega body) with rotations R_op [9n] (column-major); feet [N x 12n] and contacts [N x 4n] of
 * the feet's horizon over N steps of dt [s]; the reference x_des [N x 12n] = per robot
 * (ref + t_k v_des, v_des, log(R^T), 0) at t_k = (k + 1) dt (locomotion.horizon_reference at
 * yaw 0: the team keeps its heading). */
void sc_team_mpc_inputs(sc_team *T, double t, double dt, int N, double *x0, double *R_op, double *feet,
                        double *contact, double *x_des) {
  const int n = T->n;
  int i, k, j;
  for (i = 0; i < n; ++i) {
    sc_robot *r = &T->robot[i];
    const double *M = r->R; /* column-major R: its memory is R^T row-major */
    const double *ref = T->ref + 3 * i, *v_des = T->v_des + 3 * i;
    double *h_feet = r->horizon, *h_contact = r->horizon + 12 * N, rot[3], c, th;
    r->legs_horizon(r->legs, t, dt, N, r->p_feet, h_feet, h_contact);
    for (k = 0; k < N; ++k) {
      for (j = 0; j < 12; ++j) feet[12 * n * k + 12 * i + j] = h_feet[12 * k + j];
      for (j = 0; j < 4; ++j) contact[4 * n * k + 4 * i + j] = h_contact[4 * k + j];
    }
    c = 0.5 * (M[0] + M[4] + M[8] - 1.0); /* log(R^T) (srb.log_so3) */
    c = c < -1.0 ? -1.0 : (c > 1.0 ? 1.0 : c);
    th = acos(c);
    rot[0] = 0.5 * (M[7] - M[5]);
    rot[1] = 0.5 * (M[2] - M[6]);
    rot[2] = 0.5 * (M[3] - M[1]);
    if (!(th < 1e-9))
      for (j = 0; j < 3; ++j) rot[j] = rot[j] * th / sin(th);
    for (k = 0; k < N; ++k) {
      double *x = x_des + 12 * n * k + 12 * i;
      const double tk = dt * (k + 1);
      for (j = 0; j < 3; ++j) {
        x[j] = ref[j] + tk * v_des[j];
        x[3 + j] = v_des[j];
        x[6 + j] = rot[j];
        x[9 + j] = 0.0;
      }
    }
    for (j = 0; j < 3; ++j) {
      x0[12 * i + j] = r->c[j];
      x0[12 * i + 3 + j] = r->com_vel[j];
      x0[12 * i + 6 + j] = 0.0;
      x0[12 * i + 9 + j] = r->v[3 + j];
    }
    for (j = 0; j < 9; ++j) R_op[9 * i + j] = r->R[j];
  }
}

/* Returns the number of whole-body QPs that failed (each robot's status says which). */
int sc_team_control(sc_team *T, double t) {
  int i, k, failed = 0;
  for (k = 0; k < 3 * T->n; ++k) T->rod_force[k] = 0.0;
  for (k = 0; k < T->n_rods; ++k) { /* F_i = sum over rods (m_i - m_j) lambda (formation_srb.rod_forces) */
    const int a = T->rod_ends[2 * k], b = T->rod_ends[2 * k + 1];
    for (i = 0; i < 3; ++i) {
      const double d = T->mounts[3 * a + i] - T->mounts[3 * b + i];
      T->rod_force[3 * a + i] += d * T->lam[k];
      T->rod_force[3 * b + i] -= d * T->lam[k];
    }
  }
  for (i = 0; i < T->n; ++i) {
    sc_robot *r = &T->robot[i];
    const double *f = T->f_des + 12 * i, *F = T->rod_force + 3 * i;
    r->legs_swing(r->legs, t, r->targets, r->targets + 12, r->targets + 24);
    for (k = 0; k < 3; ++k) /* what the MPC's forces imply (locomotion.com_acceleration) */
      r->c_ddot[k] = ((f[k] + f[3 + k] + f[6 + k] + f[9 + k]) + F[k]) / r->mass;
    r->c_ddot[2] -= r->gravity;
    r->status = r->wbc(r->wbc_io);
    for (k = 0; k < 12; ++k) r->applied[k] = r->status == 0 ? r->forces_out[k] : f[k];
    failed += r->status != 0;
  }
  return failed;
}

/* A tick on which neither the planner nor the MPC runs. Returns sc_team_estimate's code if it
 * failed (nothing else ran), else the number of failed whole-body QPs. */
int sc_team_tick(sc_team *T, double t) {
  const int status = sc_team_estimate(T, t);
  if (status != 0) return status;
  sc_team_feet(T, t);
  return sc_team_control(T, t);
}
