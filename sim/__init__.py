"""The simulated flight-controller process (``sr-mav sim``): sr_mav's FC core behind MAVLink over UDP."""
