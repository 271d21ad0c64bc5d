/* A board-agnostic main for the node: the loop of node_posix.c without an OS.  Fill in the
 * board_* functions with the board's clock, radio and sleep, and read_state()/write_input()
 * (apmpc_adapter.h) with its sensors and actuators; the key lives in a flash slot.
 * Built with -DAPMPC_BOARD_STUBS, the hooks are empty stubs (for a size measurement). */
#include <string.h>

#include "apmpc_adapter.h"
#include "apmpc_node.h"

double board_time(void);                        /* scenario time, seconds since start */
double board_wall(void);                        /* Unix time (the envelope's time window) */
uint64_t board_random64(void);                  /* a random session number */
size_t board_receive(uint8_t *buf, size_t cap); /* a received datagram (0: none) */
void board_send(const uint8_t *buf, size_t len);
void board_sleep_until(double t);               /* wake at t, or on a received datagram */
extern const uint8_t apmpc_key_slots[][64];     /* the keys in flash, by APMPC_KEY_SLOT */

static apmpc_node node;
static uint8_t rx[APMPC_ENVELOPE_HEADER_PLANT + APMPC_MAX_PAYLOAD + APMPC_TAG_SIZE];
static uint8_t tx[APMPC_REPORT_DATAGRAM];

#if APMPC_ESTIMATOR
#define APMPC_MEASURED APMPC_P          /* the sensor's y */
#else
#define APMPC_MEASURED APMPC_N          /* the state x */
#endif

int main(void)
{
    double x[APMPC_MEASURED], u[APMPC_M], t, t_next;
    size_t len;
    node_init(&node, apmpc_key_slots[APMPC_KEY_SLOT], 64, APMPC_PLANT_ID != 0, APMPC_PLANT_ID,
              board_random64(), board_wall());
    for (;;) {
        t = board_time();
        read_state(t, x);
        while ((len = board_receive(rx, sizeof rx)) != 0)
            node_on_datagram(&node, rx, len, t, board_wall());
        t_next = node_step(&node, t, x, u);
        write_input(t, u);
        while (node_poll_report(&node, tx, sizeof tx, &len, board_wall()))
            board_send(tx, len);
        board_sleep_until(t_next);
    }
}

#ifdef APMPC_BOARD_STUBS
static volatile double clock_;
static volatile uint8_t wire[APMPC_REPORT_DATAGRAM];
const uint8_t apmpc_key_slots[1][64] = {{0}};
double board_time(void) { return clock_; }
double board_wall(void) { return 1.7e9 + clock_; }
uint64_t board_random64(void) { return 0x9e3779b97f4a7c15u; }
size_t board_receive(uint8_t *buf, size_t cap) { (void)buf; (void)cap; return 0; }
void board_send(const uint8_t *buf, size_t len) { memcpy((void *)wire, buf, len < sizeof wire ? len : sizeof wire); }
void board_sleep_until(double t) { clock_ = t; }
void read_state(double t, double *x) { int i; for (i = 0; i < APMPC_MEASURED; ++i) x[i] = t; }
void write_input(double t, const double *u) { (void)t; wire[0] = (uint8_t)u[0]; }
void _exit(int code);
void _exit(int code) { (void)code; for (;;) {} }
#endif
