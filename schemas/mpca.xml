<?xml version="1.0"?>
<!--
  MPCA allocator wire schema (docs/design.md §5): a MAVLink 2 dialect on top of common.xml.

  Message ids: private block 53000 - 53009 (six used, 53006 - 53009 reserved). Clear of common.xml
  (0 - 12999 in the vendored copy) and of every public dialect's allocated range (see tests/test_wire_schema.py).
  Units: SI and radians throughout. Matrices are row-major. At most 8 surfaces; unused entries are 0.

  common.xml, standard.xml and minimal.xml beside this file are vendored unchanged from pymavlink 2.4.50
  (dialects/v20), so the codec does not change when pymavlink's own copy does.
  Regenerate the codec with: python -m mpca.schemas.generate
-->
<mavlink>
  <include>common.xml</include>
  <enums>
    <enum name="MPCA_FAILURE_KIND">
      <description>Kind of a control-surface failure (same values as mpca.schemas.contract.FailureKind).</description>
      <entry value="0" name="MPCA_FAILURE_KIND_NONE">
        <description>Healthy: clears an earlier failure of this surface.</description>
      </entry>
      <entry value="1" name="MPCA_FAILURE_KIND_LOCKED">
        <description>Stuck at a position (field position, rad).</description>
      </entry>
      <entry value="2" name="MPCA_FAILURE_KIND_LOSS">
        <description>Moves, but its effectiveness column scales by (1 - loss_fraction).</description>
      </entry>
      <entry value="3" name="MPCA_FAILURE_KIND_FLOATING">
        <description>No longer follows commands; trails with the local flow.</description>
      </entry>
    </enum>
    <enum name="MPCA_METHOD">
      <description>Allocation method that produced a command.</description>
      <entry value="1" name="MPCA_METHOD_MPCA">
        <description>Model-predictive dynamic control allocation.</description>
      </entry>
      <entry value="2" name="MPCA_METHOD_MOIC">
        <description>Static allocation by mixed optimisation (MOIC, a 1-norm LP: the fallback).</description>
      </entry>
      <entry value="3" name="MPCA_METHOD_HOLD">
        <description>Last good command held.</description>
      </entry>
      <entry value="4" name="MPCA_METHOD_PINV">
        <description>Static allocation by weighted pseudo-inverse with redistribution.</description>
      </entry>
      <entry value="5" name="MPCA_METHOD_WLS">
        <description>Static allocation by weighted least squares (active set).</description>
      </entry>
    </enum>
    <enum name="MPCA_STATUS_FLAGS" bitmask="true">
      <description>Flags of one surface-commands message.</description>
      <entry value="1" name="MPCA_STATUS_FLAGS_FALLBACK">
        <description>A fallback method answered (not the configured one).</description>
      </entry>
      <entry value="2" name="MPCA_STATUS_FLAGS_DEADLINE_MISS">
        <description>The step missed its deadline.</description>
      </entry>
      <entry value="4" name="MPCA_STATUS_FLAGS_STALE">
        <description>No demand for 5 periods: holding the last command.</description>
      </entry>
      <entry value="8" name="MPCA_STATUS_FLAGS_SOLVER_INACCURATE">
        <description>The solver stopped at reduced accuracy; the command is usable.</description>
      </entry>
      <entry value="16" name="MPCA_STATUS_FLAGS_SATURATED">
        <description>Some surface saturates (see field saturation).</description>
      </entry>
      <entry value="32" name="MPCA_STATUS_FLAGS_INPUT_REJECTED">
        <description>This step's input was rejected; the last good command is held.</description>
      </entry>
      <entry value="64" name="MPCA_STATUS_FLAGS_FAILURE_ACTIVE">
        <description>At least one surface failure is in force.</description>
      </entry>
      <entry value="128" name="MPCA_STATUS_FLAGS_FAILURE_UNCONFIRMED">
        <description>The demand reports a failure (its failure_mask) that the allocator does not have in force, after a restart say: nothing was allocated (method HOLD). The client must not use this command: it re-sends its failures and holds.</description>
      </entry>
    </enum>
    <enum name="MPCA_DEMAND_FLAGS" bitmask="true">
      <description>Flags of one demand bundle.</description>
      <entry value="1" name="MPCA_DEMAND_FLAGS_HAS_ACTUATOR_STATE">
        <description>The bundle carries MPCA_ACTUATOR_STATE.</description>
      </entry>
      <entry value="2" name="MPCA_DEMAND_FLAGS_NEW_RUN">
        <description>A new simulator run: sequence numbering starts afresh.</description>
      </entry>
      <entry value="4" name="MPCA_DEMAND_FLAGS_LOCKSTEP">
        <description>The simulator runs in lockstep (waits for each command): the allocator never abandons its primary method for time; overruns are still counted.</description>
      </entry>
    </enum>
    <enum name="MPCA_REJECT_CAUSE">
      <description>Why an input was rejected (index into MPCA_ALLOCATOR_STATUS.rejected_by_cause).</description>
      <entry value="0" name="MPCA_REJECT_CAUSE_BAD_CRC">
        <description>CRC or CRC_EXTRA mismatch (corrupt frame, or a peer built from another schema).</description>
      </entry>
      <entry value="1" name="MPCA_REJECT_CAUSE_UNKNOWN_ID">
        <description>Message id not in this dialect.</description>
      </entry>
      <entry value="2" name="MPCA_REJECT_CAUSE_NOT_FINITE">
        <description>A NaN or infinite value.</description>
      </entry>
      <entry value="3" name="MPCA_REJECT_CAUSE_BAD_DIMENSION">
        <description>A surface or preview count that does not match the vehicle.</description>
      </entry>
      <entry value="4" name="MPCA_REJECT_CAUSE_SEQUENCE_BACKWARDS">
        <description>A sequence number that goes backwards within one run.</description>
      </entry>
      <entry value="5" name="MPCA_REJECT_CAUSE_UNKNOWN_SURFACE">
        <description>A failure for a surface the vehicle does not have.</description>
      </entry>
      <entry value="6" name="MPCA_REJECT_CAUSE_INCOMPLETE">
        <description>A bundle missing its parts, or a frame cut short.</description>
      </entry>
      <entry value="7" name="MPCA_REJECT_CAUSE_OTHER">
        <description>Any other invalid input (bad enum value, value out of range).</description>
      </entry>
      <entry value="8" name="MPCA_REJECT_CAUSE_RUN_BUSY">
        <description>A demand or failure report of another run while one run is active on this vehicle id (answered within the last 5 periods).</description>
      </entry>
    </enum>
  </enums>
  <messages>
    <message id="53000" name="MPCA_EFFECTIVENESS">
      <description>Demand bundle, part 1: control effectiveness G(theta) of the healthy vehicle at the current flight condition.</description>
      <field type="uint64_t" name="time_usec" units="us">Simulation time of the step.</field>
      <field type="uint32_t" name="run_id">Simulator run id; the same in every message of the bundle.</field>
      <field type="uint32_t" name="sequence">Step sequence number within the run; the same in every message of the bundle.</field>
      <field type="uint8_t" name="surface_count">Number of surfaces m (1..8); must match the vehicle.</field>
      <field type="float[3]" name="theta">Flight condition: Mach (-), angle of attack (rad), dynamic pressure (Pa).</field>
      <field type="float[24]" name="effectiveness">G, 3x8 row-major (rows roll, pitch, yaw), rad/s^2 per rad; columns m..7 are 0.</field>
    </message>
    <message id="53001" name="MPCA_ACTUATOR_STATE">
      <description>Demand bundle, part 2 (optional): measured actuator state.</description>
      <field type="uint64_t" name="time_usec" units="us">Simulation time of the step.</field>
      <field type="uint32_t" name="run_id">Simulator run id.</field>
      <field type="uint32_t" name="sequence">Step sequence number within the run.</field>
      <field type="uint8_t" name="surface_count">Number of surfaces m (1..8); must match the vehicle.</field>
      <field type="float[8]" name="position" units="rad">Surface deflections (rad); entries m..7 are 0.</field>
      <field type="float[8]" name="rate" units="rad/s">Surface deflection rates (rad/s); entries m..7 are 0.</field>
    </message>
    <message id="53002" name="MPCA_DEMAND">
      <description>Demand bundle, last part: the angular-acceleration demand with its preview.</description>
      <field type="uint64_t" name="time_usec" units="us">Simulation time of the step.</field>
      <field type="uint32_t" name="run_id">Simulator run id.</field>
      <field type="uint32_t" name="sequence">Step sequence number within the run.</field>
      <field type="uint8_t" name="flags" enum="MPCA_DEMAND_FLAGS" display="bitmask">Bundle flags.</field>
      <field type="uint8_t" name="preview_count">Number of preview steps n (0..10).</field>
      <field type="float[3]" name="y_des">Intercept-corrected demand y_des(k): roll, pitch, yaw (rad/s^2).</field>
      <field type="float[30]" name="preview">y_des(k+1..k+10), 10x3 row-major (rad/s^2); rows n..9 are 0.</field>
      <extensions/>
      <field type="uint8_t" name="failure_mask">Bit j set: the client has reported surface j failed and takes that failure to be in force. A bit the allocator does not have in force makes it answer FAILURE_UNCONFIRMED without allocating.</field>
    </message>
    <message id="53003" name="MPCA_FAILURE">
      <description>Failure status of one surface (sent when it changes, and may be repeated).</description>
      <field type="uint64_t" name="time_usec" units="us">Simulation time of the report.</field>
      <field type="uint32_t" name="run_id">Simulator run id.</field>
      <field type="uint8_t" name="surface">Surface index in the vehicle's order (0..m-1).</field>
      <field type="uint8_t" name="kind" enum="MPCA_FAILURE_KIND">Failure kind.</field>
      <field type="float" name="position" units="rad">LOCKED: where the surface is stuck (rad); 0 otherwise.</field>
      <field type="float" name="loss_fraction">LOSS: fraction of effectiveness lost (0 healthy .. 1 none left); 0 otherwise.</field>
    </message>
    <message id="53004" name="MPCA_SURFACE_COMMANDS">
      <description>The allocator's answer to one demand bundle.</description>
      <field type="uint64_t" name="time_usec" units="us">Echo of the demand's time_usec.</field>
      <field type="uint32_t" name="run_id">Echo of the demand's run id.</field>
      <field type="uint32_t" name="sequence">Echo of the demand's sequence number.</field>
      <field type="uint8_t" name="surface_count">Number of surfaces m.</field>
      <field type="float[8]" name="command" units="rad">Surface deflection commands (rad); entries m..7 are 0.</field>
      <field type="float[3]" name="unallocated">Unallocated angular acceleration, roll, pitch, yaw (rad/s^2).</field>
      <field type="uint8_t[8]" name="saturation">Per-surface saturation bits: 1 position upper, 2 position lower, 4 rate upper, 8 rate lower.</field>
      <field type="uint8_t" name="method" enum="MPCA_METHOD">Method that produced the command.</field>
      <field type="uint16_t" name="status_flags" enum="MPCA_STATUS_FLAGS" display="bitmask">Status flags.</field>
      <field type="uint16_t" name="iterations">Solver iterations (0 for non-iterative methods).</field>
      <field type="uint32_t" name="compute_time_us" units="us">Time from the demand's arrival to the allocator's answer (before it is encoded and published).</field>
    </message>
    <message id="53005" name="MPCA_ALLOCATOR_STATUS">
      <description>Allocator health, at 5 Hz. Counters are cumulative since the allocator started; received = answered + rejected.</description>
      <field type="uint64_t" name="time_usec" units="us">Allocator wall clock at publication (Unix epoch).</field>
      <field type="uint32_t" name="steps">Allocation steps run.</field>
      <field type="uint32_t" name="received">Packets received on the demand topic (well formed or not).</field>
      <field type="uint32_t" name="answered">Demands answered with a command.</field>
      <field type="uint32_t" name="rejected">Demand packets rejected (the last good command stays in force).</field>
      <field type="uint32_t[8]" name="rejected_by_cause">Rejected input packets of every topic (demands and failure reports), indexed by MPCA_REJECT_CAUSE.</field>
      <field type="uint32_t" name="deadline_misses">Steps that missed their deadline.</field>
      <field type="uint32_t" name="fallbacks">Steps answered by a fallback method.</field>
      <field type="uint32_t" name="stale_holds">Periods held because no demand arrived (STALE).</field>
      <field type="uint32_t" name="compute_p50_us" units="us">Median compute time over the recent window.</field>
      <field type="uint32_t" name="compute_p99_us" units="us">99th-percentile compute time over the recent window.</field>
      <field type="uint8_t" name="failure_mask">Bit j set: surface j has a failure in force.</field>
      <field type="uint8_t" name="method" enum="MPCA_METHOD">Configured method.</field>
      <extensions/>
      <field type="uint32_t[4]" name="stage_p50_us" units="us">Median time of each stage of a step over the recent window: decode (arrival to a checked demand), allocate, encode, publish.</field>
      <field type="uint32_t[4]" name="stage_p99_us" units="us">99th percentile of the same stages.</field>
      <field type="uint32_t[4]" name="rejected_more_causes">Rejected input packets of MPCA_REJECT_CAUSE 8..11, continuing rejected_by_cause.</field>
      <field type="uint32_t" name="active_run_id">The run that owns this vehicle id now (its demands are answered, any other run's are rejected as RUN_BUSY); 0 when none is active (no demand yet, or none for 5 periods).</field>
    </message>
  </messages>
</mavlink>
