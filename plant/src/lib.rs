//! Simulated 22-t hydraulic excavator: rigid-body boom/arm/swing dynamics, cylinders, valves,
//! pump under positive-flow control, relief valve, engine gears, payload, sensors, and
//! virtual ECUs that speak the `drivers` codecs.
#![deny(missing_docs)]
