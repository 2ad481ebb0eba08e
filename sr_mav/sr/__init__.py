"""Software rejuvenation: the SR cycle, who decides the setpoint, and the FC as pure logic.

The SC -> CP -> MC -> RB state machine (``state_machine``), the companion's supervisor (``supervisor``),
the setpoint governors and their registry (``governors``), the attacks an MC window allows (``attacks``),
ground-truth safety metrics (``monitor``), the simulated flight controller without its radio
(``fc_core``), the float32 values and Copter modes the wire imposes (``wire``), and the in-process
mission with its compiled SC ticks (``mission``, ``fast_sc``), and the closed-loop identification flight
flown on the FC core (``identify_flight``). No sockets and no clocks: the FC process,
the companion and the gym env all run this code.

May import: ``sr_mav.control``, ``sr_mav.vehicle``, ``sr_mav.config``, ``sr_mav.errors``.
"""
