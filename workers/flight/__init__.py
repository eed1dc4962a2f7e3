"""The flight stack: real-time flight sessions against a MAVLink vehicle or the virtual drone.

    frames.py         ENU/FLU <-> NED/FRD, converted at the link boundary, once
    connection.py     MAVLink connection strings as MAVLink users write them (validated, parsed)
    mavlink_io.py     pymavlink (MAVLink 2, common dialect), PX4 / ArduPilot mode numbers
    driver.py         the Driver protocol and VehicleState; MavlinkDriver (offboard body rates + thrust)
    virtual_drone.py  ``python -m workers.flight.virtual_drone``: the simulator as a MAVLink vehicle
    faults.py         fault schedules of the virtual drone (link drop, delay, loss, battery, motor)
    supervisor.py     the safety supervisor: pre-flight checks, geofence, watchdog, battery, kill
    session.py        the flight job: the real-time loop, logging, failsafe responses

This package is remote-side code: nothing here imports ``platform`` or Ray at module level (the
virtual drone imports only ``sim``). Light on purpose: modules are imported where they are used.
"""
