#ifndef SKYFW_HAL_HOST_H
#define SKYFW_HAL_HOST_H
#include <stdio.h>

#include "../src/hal.h"

/* uart: descriptor the sentences go to; req/rep: the simulated ADC's request and reply streams. */
void hal_host_init(int uart, FILE *req, FILE *rep);
/* Non-zero once the ADC's reply stream ended (the simulator went away). */
int hal_host_stopped(void);
#endif
