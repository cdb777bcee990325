/* A run of quiet ticks of the team in MuJoCo, in one C call: the ticks on which neither the
 * planner nor the MPC runs, nothing is recorded and no push starts or ends (`quiet_ticks.py`).
 *
 * Why. Four ticks in five are quiet. Each costs ≈ 150 µs of compiled work (the physics step,
 * the team's C tick) and, driven from Python, ≈ 200 µs more of glue: the measurements' objects,
 * the copies into the filters' inputs, the torques' list, the latency's FIFO. Here each tick is
 * what `loop.run`'s tick does with `MujocoBackend` and `TeamStack` (the same calls on the same
 * arrays, in the same order), so a run is the same bits with or without this (tested).
 *
 * Per tick j: the measurements (`sc_mujoco_read`, with the white noise drawn for the tick by
 * numpy), each robot's 34 measured values into its filter's inputs and its 4 foot forces, the
 * team's tick (`sc_team_tick`, timed), the torques into the actuators (`sc_mujoco_write`, then the
 * latency's FIFO `perturbation.CommandDelay`, if any), and the physics step (mj_step2 then
 * mj_step1, `MujocoBackend.step`). A tick whose whole-body QP failed, or whose filter or terms
 * failed, stops the run before its torques are written: Python books it (`TeamTick.finish`).
 */
#define _POSIX_C_SOURCE 199309L /* clock_gettime */
#include <string.h>
#include <time.h>

typedef int (*sc_tick_fn)(void *team, double t);
typedef void (*sc_read_fn)(const void *io, const double *white, double *out);
typedef int (*sc_write_fn)(const void *io, const double *tau);
typedef void (*sc_mj_fn)(const void *model, void *data);

typedef struct {
  int n;                        /* robots */
  void *team;                   /* sc_team of team_tick.c */
  sc_tick_fn tick;              /* sc_team_tick */
  const void *io;               /* sc_mujoco_io of mujoco_io.c */
  sc_read_fn read;              /* sc_mujoco_read */
  sc_write_fn write;            /* sc_mujoco_write */
  const void *model;            /* mjModel* */
  void *data;                   /* mjData* */
  sc_mj_fn step1, step2;        /* mj_step1, mj_step2 */
  double **measured;            /* [n] each filter's 34 measured inputs */
  double *foot_force;           /* [n x 4] the team tick's foot forces [N] */
  double *rows;                 /* [n x 38] one tick's measurements (mujoco_io.c's rows) */
  const double *tau;            /* [n x 12] the team tick's torques [N m] */
  double *last_tau;             /* [n x 12] the last written tick's (the WBCs' fallback) */
  int per_tick;                 /* white noise values per tick */
  /* the latency's FIFO (perturbation.CommandDelay): rows [length x nu], NULL if none */
  double *delay_rows;
  int delay_length, nu, head, started;
  const double *staged;         /* [nu] what sc_mujoco_write clamps into */
  double *ctrl;                 /* [nu] mjData's ctrl */
  const int *ctrl_ids;          /* [12 n] the robots' actuators */
} sc_quiet;

static double now_us(void) {
  struct timespec ts;
  clock_gettime(CLOCK_MONOTONIC, &ts);
  return 1e6 * (double)ts.tv_sec + 1e-3 * (double)ts.tv_nsec;
}

/* CommandDelay._apply: the command acting now into ctrl (the robots' actuators only). */
static void apply(sc_quiet *Q, const double *command) {
  int k;
  for (k = 0; k < 12 * Q->n; ++k) Q->ctrl[Q->ctrl_ids[k]] = command[Q->ctrl_ids[k]];
}

/* CommandDelay.push then _apply. */
static void delay_push(sc_quiet *Q) {
  double *row = Q->delay_rows + Q->head * Q->nu;
  int k;
  memcpy(row, Q->staged, sizeof(double) * Q->nu);
  if (!Q->started) {
    for (k = 0; k < Q->delay_length; ++k) memcpy(Q->delay_rows + k * Q->nu, Q->staged, sizeof(double) * Q->nu);
    Q->started = 1;
  }
  apply(Q, Q->delay_rows + ((Q->head + 1) % Q->delay_length) * Q->nu);
}

/* CommandDelay.tick then _apply. */
static void delay_tick(sc_quiet *Q) {
  const double *last = Q->delay_rows + Q->head * Q->nu;
  Q->head = (Q->head + 1) % Q->delay_length;
  memmove(Q->delay_rows + Q->head * Q->nu, last, sizeof(double) * Q->nu);
  if (Q->started) apply(Q, Q->delay_rows + ((Q->head + 1) % Q->delay_length) * Q->nu);
}

/* Ticks k0 .. k0 + count - 1 at times (k0 + j) dt [s], white [count x per_tick]; control_us[j]
 * the team tick's time [µs]. Returns the ticks done. If it returns j < count, tick j's
 * controller ran but its torques were not written: *code is sc_team_tick's (a negative code:
 * its filter or terms failed; positive: that many whole-body QPs failed), or -1000 - r when
 * robot r's torques were not finite. */
int sc_quiet_ticks(sc_quiet *Q, int k0, int count, double dt, const double *white, double *control_us,
                   int *code) {
  int j, i, status;
  for (j = 0; j < count; ++j) {
    const double t = (double)(k0 + j) * dt;
    double start;
    Q->read(Q->io, white + j * Q->per_tick, Q->rows);
    for (i = 0; i < Q->n; ++i) {
      memcpy(Q->measured[i], Q->rows + 38 * i, sizeof(double) * 34);
      memcpy(Q->foot_force + 4 * i, Q->rows + 38 * i + 34, sizeof(double) * 4);
    }
    start = now_us();
    status = Q->tick(Q->team, t);
    control_us[j] = now_us() - start;
    if (status != 0) {
      *code = status;
      return j;
    }
    status = Q->write(Q->io, Q->tau);
    if (status >= 0) {
      *code = -1000 - status;
      return j;
    }
    memcpy(Q->last_tau, Q->tau, sizeof(double) * 12 * Q->n);
    if (Q->delay_rows) delay_push(Q);
    Q->step2(Q->model, Q->data);
    Q->step1(Q->model, Q->data);
    if (Q->delay_rows) delay_tick(Q);
  }
  *code = 0;
  return count;
}
