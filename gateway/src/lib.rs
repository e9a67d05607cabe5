//! The hardware-in-the-loop gateway: transports, estimator, safety supervisor, the 50 Hz
//! control loop, MCAP field logging and configuration loading.
