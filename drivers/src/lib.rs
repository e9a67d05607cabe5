//! Sans-I/O protocol layer shared by the gateway and the simulated plant.
//!
//! It owns every byte that crosses the CAN bus or the UDP links: J1939 identifiers, the
//! inclinometer, swing-encoder, valve-driver and engine messages, the CAN-over-UDP tunnel
//! and the authenticated supervisory link. It opens no sockets and allocates nothing per frame.
#![deny(missing_docs)]
