/* The MuJoCo backend's per-tick gather and scatter, in C: what `MujocoBackend.read_reference`
 * and `write_reference` (mujoco_backend.py) do with numpy, on mjData's own arrays.
 *
 * Why. Gathering each robot's encoders and IMU, adding biases and noise, and building the
 * noisy quaternion cost ≈ 30 µs a tick for the pair in numpy, writing the torques ≈ 14 µs: a
 * fifth of the whole loop. The white noise is still drawn by numpy (the same stream); the
 * sums here are the reference's, in its order, so the measurements are the same bits.
 *
 * A measurement row [38]: joint q [12] [rad], joint v [12] [rad/s], gyro [3] [rad/s],
 * accelerometer [3] [m/s^2], quaternion x y z w [4], foot forces [4] [N].
 */
#include <math.h>

typedef struct {
  int n;                                /* robots */
  const double *qpos, *qvel, *sensordata; /* mjData's arrays */
  double *ctrl;
  const int *joint_q, *joint_v;         /* [n x 12] qpos / qvel addresses, model joint order */
  const int *sensor_rows;               /* [n x 10] gyro, accelerometer, touch addresses */
  const int *imu_quat;                  /* [n] the IMU quaternion's address (w x y z) */
  const int *ctrl_ids;                  /* [n x 12] actuators, model joint order */
  const double *offsets;                /* [n x 34] constant biases (joints, IMU, feet) */
  const double *tau_max;                /* [n x 12] [N m] */
  int orientation_noise;                /* each robot's white noise starts with 3 of rotation */
  int per_robot;                        /* white noise values per robot */
} sc_mujoco_io;

void sc_mujoco_read(const sc_mujoco_io *io, const double *white, double *out) {
  int r, k;
  for (r = 0; r < io->n; ++r) {
    const double *wh = white + r * io->per_robot, *off = io->offsets + 34 * r, *s = io->sensordata;
    const double *q = s + io->imu_quat[r];
    double *row = out + 38 * r, w = q[0], x = q[1], y = q[2], z = q[3];
    if (io->orientation_noise) { /* q (x) exp(delta / 2), delta in the trunk frame */
      const double dx = wh[0] / 2.0, dy = wh[1] / 2.0, dz = wh[2] / 2.0;
      const double x1 = w * dx + x + y * dz - z * dy, y1 = w * dy - x * dz + y + z * dx;
      const double z1 = w * dz + x * dy - y * dx + z, w1 = w - x * dx - y * dy - z * dz;
      const double norm = sqrt(x1 * x1 + y1 * y1 + z1 * z1 + w1 * w1);
      x = x1 / norm, y = y1 / norm, z = z1 / norm, w = w1 / norm;
      wh += 3;
    }
    for (k = 0; k < 12; ++k) {
      row[k] = (io->qpos[io->joint_q[12 * r + k]] + off[k]) + wh[k];
      row[12 + k] = (io->qvel[io->joint_v[12 * r + k]] + off[12 + k]) + wh[12 + k];
    }
    for (k = 0; k < 6; ++k) row[24 + k] = (s[io->sensor_rows[10 * r + k]] + off[24 + k]) + wh[24 + k];
    row[30] = x, row[31] = y, row[32] = z, row[33] = w;
    for (k = 0; k < 4; ++k) row[34 + k] = (s[io->sensor_rows[10 * r + 6 + k]] + off[30 + k]) + wh[30 + k];
  }
}

/* tau [n x 12] [N m], clipped to tau_max, into ctrl. Returns -1, or the first robot with a
 * non-finite torque (then nothing is written). */
int sc_mujoco_write(const sc_mujoco_io *io, const double *tau) {
  int k;
  for (k = 0; k < 12 * io->n; ++k)
    if (!isfinite(tau[k])) return k / 12;
  for (k = 0; k < 12 * io->n; ++k) {
    const double m = io->tau_max[k], v = tau[k];
    io->ctrl[io->ctrl_ids[k]] = v < -m ? -m : (v > m ? m : v);
  }
  return -1;
}
