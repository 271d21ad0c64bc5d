# The plant node of `apmpc codegen-node`.
#   make                 apmpc-node: the POSIX twin of `apmpc plant` (simulated model)
#   make ADAPTER=rig.c   apmpc-node on the user's read_state()/write_input() (apmpc_adapter.h)
#   make shared          libapmpc_node.so: the core, for tests (ctypes)
#   make board           apmpc-node-m4.elf: node_board.c for a Cortex-M4F (gcc-arm-none-eabi)
CC ?= cc
CFLAGS ?= -std=c99 -O2 -Wall -Wextra -Wno-unused-parameter
# a fused multiply-add would change the last bits of the inputs: never contract
NODE_FLAGS = -ffp-contract=off
ARM_CC ?= arm-none-eabi-gcc
ARM_FLAGS ?= -mcpu=cortex-m4 -mthumb -mfloat-abi=hard -mfpu=fpv4-sp-d16 -Os -std=c99 \
             -ffunction-sections -fdata-sections -fstack-usage -fcallgraph-info=su --specs=nano.specs
CORE = apmpc_node.c sha256.c $(wildcard apmpc_ekf.c)
HEADERS = apmpc_node.h apmpc_config.h sha256.h $(wildcard apmpc_ekf.h apmpc_ekf_work.h)

ifeq ($(ADAPTER),)
apmpc-node: node_posix.c $(CORE) apmpc_model.c $(HEADERS) apmpc_sim.h
	$(CC) $(CFLAGS) $(NODE_FLAGS) -o $@ node_posix.c $(CORE) apmpc_model.c -lm
else
apmpc-node: node_posix.c $(CORE) $(ADAPTER) $(HEADERS) apmpc_sim.h
	$(CC) $(CFLAGS) $(NODE_FLAGS) -DAPMPC_ADAPTER -o $@ node_posix.c $(CORE) $(ADAPTER) -lm
endif

shared: libapmpc_node.so
libapmpc_node.so: $(CORE) $(HEADERS)
	$(CC) $(CFLAGS) $(NODE_FLAGS) -fPIC -shared -o $@ $(CORE) -lm

board: apmpc-node-m4.elf
apmpc-node-m4.elf: node_board.c $(CORE) $(HEADERS)
	$(ARM_CC) $(ARM_FLAGS) $(NODE_FLAGS) -DAPMPC_BOARD_STUBS -nostartfiles \
	    -Wl,--gc-sections -Wl,-e,main -o $@ node_board.c $(CORE) -lm

clean:
	rm -f apmpc-node libapmpc_node.so apmpc-node-m4.elf *.su *.ci

.PHONY: shared board clean
