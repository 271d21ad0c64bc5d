/* The plant a node drives.  node_posix.c integrates the scenario's model (apmpc_model.c) unless
 * it is built with -DAPMPC_ADAPTER (make ADAPTER=my_rig.c): then these two functions of the
 * user's file read the state and write the input, as a PlantAdapter of `apmpc plant --adapter`
 * does, at every event and every output step.  node_board.c calls the same two on a board. */
#ifndef APMPC_ADAPTER_H
#define APMPC_ADAPTER_H

#include "apmpc_config.h"

/* x(t), APMPC_N values, at scenario time t; on a board with an estimator (APMPC_ESTIMATOR),
 * the sensor's y(t) = C x + D u + v instead, APMPC_P values (node_posix.c simulates the
 * sensor itself and takes no adapter with output feedback) */
void read_state(double t, double *x);
/* apply u, APMPC_M values, from scenario time t on */
void write_input(double t, const double *u);

#endif
