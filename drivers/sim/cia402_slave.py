"""The CiA 402 side of a simulated drive: the power state machine the controlword drives, faults and
their EMCY, the modes of operation (profile position, homing, cyclic synchronous position), the motion
of one interpolation period and the objects the drive reports from it (statusword, positions, inputs)."""
from __future__ import annotations

import struct

from drivers import cia402 as c, protocol as p
from drivers.cia402 import State
from drivers.sim.drive_base import DriveBase

SUPPORTED_MODES = frozenset({int(c.Mode.PROFILE_POSITION), int(c.Mode.HOMING), int(c.Mode.CYCLIC_SYNC_POSITION)})
HOMING_METHODS = frozenset({17, 18, 35, 37})
ENABLED_LIKE = frozenset({State.OPERATION_ENABLED, State.QUICK_STOP_ACTIVE, State.FAULT_REACTION_ACTIVE})

# constants of the SYNC fast path (_integrate, _csp_step, _update_outputs, _csp_statusword)
_OE = State.OPERATION_ENABLED
_DI_NEG = p.DIGITAL_INPUT_NEG_LIMIT
_DI_POS = p.DIGITAL_INPUT_POS_LIMIT
_NOT_GENERIC = ~p.ERR_REG_GENERIC
_CSP_EXTRA = c.SW_VOLTAGE_ENABLED | c.SW_REMOTE | c.SW_CSP_FOLLOWS_COMMAND
_SW_WARNING = c.SW_WARNING
_SW_INTERNAL_LIMIT = c.SW_INTERNAL_LIMIT
_SW_CSP_FE = c.SW_CSP_FOLLOWING_ERROR
_SW_TARGET_REACHED = c.SW_TARGET_REACHED
_OE_STATUSWORD: dict[int, int] = {}  # extra bits -> encode_statusword(OPERATION_ENABLED, extra)


class Cia402Slave(DriveBase):
    """The drive's application (CiA 402): `write_controlword` takes the power machine's transitions,
    `fault` its fault reaction, `_integrate(dt)` one interpolation period of motion in the current
    state and mode, `_update_outputs` the objects it reports. It knows nothing of PDOs or NMT."""

    # process data and drive-internal state (reset by `_boot_defaults`)
    statusword: int
    controlword: int
    prev_controlword: int
    error_code: int
    error_register: int
    mode_display: int
    position_actual: int
    position_demand: int
    velocity_actual: int
    torque_actual: int
    following_error: int
    target_position: int
    digital_inputs: int
    state: State
    encoder_offset: float           # position actual = physical + offset (homing, glitches)
    motion_time: float
    fe_since: float | None          # motion time the following error left its window (0x6065); None: inside
    slow_down: tuple[State, int] | None   # a shutdown/disable operation waiting for its ramp
    limit_active: bool
    pp_active: bool
    pp_target: float
    pp_ack: bool
    pp_reached: bool
    homing_phase: str               # "", "search", "release", "done", "error"
    homing_attained: bool
    homing_error: bool

    @property
    def interpolation_period_s(self) -> float:
        """0x60C2 (mantissa·10^exponent s); 0x1006 if that is zero; 10 ms if both are."""
        t = self.interp_mantissa * 10.0 ** self.interp_exponent
        if t > 0:
            return t
        if self.cycle_period_us > 0:
            return self.cycle_period_us / 1e6
        return 0.01

    # --- the 402 machine ---------------------------------------------------------------------------
    def write_controlword(self, cw: int) -> None:
        """New controlword (from RPDO or SDO): take up to two transitions (0x0F from READY TO SWITCH ON
        is 'switch on + enable operation': 3 then 4), then the mode-specific bits."""
        prev = self.prev_controlword
        self.controlword = cw
        self.slow_down = None          # a new command ends a slow-down in progress (enable again: it goes on)
        for _ in range(2):
            new, number = c.apply_controlword(self.state, cw, prev, quick_stop_option=self.quick_stop_option)
            if number is None:
                break
            if self._slows_down(number):
                self.slow_down = (new, number)
                self._event("402", f"{c.transition_text(number)}: after the slow-down ramp (0x6084)")
                break
            self._take(new, number)
            prev = cw  # the fault-reset edge is consumed
        if self.state is State.OPERATION_ENABLED:
            self._mode_bits(cw, self.prev_controlword)
        self.prev_controlword = cw
        self._update_outputs()

    def _slows_down(self, number: int) -> bool:
        """Transition 8 (shutdown, 0x605B) or 5 (disable operation, 0x605C) from a moving axis with
        option 1: the slow-down ramp (0x6084) first, then the transition (`_integrate`); 0 takes it at
        once, torque off."""
        option = {8: self.shutdown_option, 5: self.disable_operation_option}.get(number)
        return option is not None and int(option) == 1 and self.axis.velocity != 0.0

    def _take(self, new: State, number: int) -> None:
        old = self.state
        self.state = new
        self._event("402", c.transition_text(number))
        if new is State.OPERATION_ENABLED:
            # no jump on enable: the demand and the target are where the axis is
            self.axis.freeze()
            if self.mode_display != int(c.Mode.PROFILE_POSITION):
                self.target_position = self._pos_now()
            self.fe_since = None
            self.pp_active = False
            self.pp_reached = True
            self.homing_phase = ""
            self.limit_active = False
        elif (old is State.OPERATION_ENABLED and new is not State.QUICK_STOP_ACTIVE
              and new is not State.FAULT_REACTION_ACTIVE):
            self.axis.freeze()
        elif new is State.SWITCH_ON_DISABLED and number == 15:
            self.error_code = 0
            self.error_register = 0
            self._emcy(p.EMCY_NO_ERROR, 0, fault=False)
        if new is State.QUICK_STOP_ACTIVE and c.quick_stop_ramp(self.quick_stop_option) == "none":
            self.axis.freeze()
            done, t12 = c.on_quick_stop_complete(new, self.quick_stop_option)
            if t12 is not None:
                self.state = done
                self._event("402", c.transition_text(t12))

    def fault(self, code: int, register_bits: int = 0, data: bytes = b"") -> None:
        """A drive fault: EMCY `code`, error code 0x603F, transition 13 and the fault reaction (stop on
        the quick-stop ramp), then FAULT (14). Ignored while already in fault."""
        if self.state is State.FAULT or self.state is State.FAULT_REACTION_ACTIVE:
            return
        self.error_code = code
        self._emcy(code, register_bits, data=data, fault=True)
        moving = self.state in ENABLED_LIKE and self.axis.velocity != 0.0
        self.state, n13 = c.on_fault(self.state)
        self._event("402", c.transition_text(n13))  # type: ignore[arg-type]  # not in fault yet: a transition
        self._event("fault", f"0x{code:04X} {p.emcy_text(code)}")
        if not moving:
            self.axis.freeze()
            self.state, n14 = c.on_fault_reaction_complete(self.state)
            self._event("402", c.transition_text(n14))  # type: ignore[arg-type]  # from FAULT_REACTION_ACTIVE: one
        self._update_outputs()

    def _emcy(self, code: int, register_bits: int, *, data: bytes = b"", fault: bool) -> None:
        if fault or code:
            self.error_register |= register_bits | p.ERR_REG_GENERIC
            hist = [int(self.od.get((0x1003, s), 0)) for s in range(1, 9)]
            hist = [code] + hist[:7]
            for s, v in enumerate(hist, 1):
                self.od[(0x1003, s)] = v
            self.od[(0x1003, 0)] = min(8, int(self.od.get((0x1003, 0), 0)) + 1)
        cob = int(self.od.get((0x1014, 0), p.emcy_cob_id(self.node)))
        if not cob & p.COB_ID_INVALID and self.nmt != p.NmtState.STOPPED:
            self.send(cob & p.COB_ID_MASK, p.encode_emcy(code, self.error_register, data))
        self._event("emcy", f"0x{code:04X} reg 0x{self.error_register:02X} {p.emcy_text(code)}")

    def _set_mode(self, mode: int) -> None:
        if mode == self.mode and mode == self.mode_display:
            return
        self.mode = mode
        self.mode_display = mode
        self.pp_active = False
        self.homing_phase = ""
        if self.state is State.OPERATION_ENABLED:
            self.axis.velocity = 0.0
            self.target_position = self._pos_now() if mode == int(c.Mode.CYCLIC_SYNC_POSITION) else self.target_position

    def _mode_bits(self, cw: int, prev: int) -> None:
        rising = cw & 0x10 and not prev & 0x10
        if self.mode_display == int(c.Mode.PROFILE_POSITION):
            if rising:
                target = float(self.target_position)
                if cw & c.CW_PP_RELATIVE:
                    target += self.pp_target if self.pp_active else float(self._pos_now())
                self.pp_target = self._clamp(target)
                self.pp_active = True
                self.pp_reached = False
                self.pp_ack = True
            elif not cw & 0x10:
                self.pp_ack = False
        elif self.mode_display == int(c.Mode.HOMING) and rising:
            self._start_homing()

    # --- homing ----------------------------------------------------------------------------------
    def _start_homing(self) -> None:
        method = self.homing_method
        self.homing_attained = False
        self.homing_error = False
        if method not in HOMING_METHODS:
            self.homing_phase = "error"
            self.homing_error = True
            self._event("homing", f"method {method} not supported")
            return
        if method in (35, 37):
            self._set_home_here()
            return
        switch = self.params.neg_switch if method == 17 else self.params.pos_switch
        if switch is None:
            self.homing_phase = "error"
            self.homing_error = True
            self._event("homing", f"method {method}: no limit switch on this axis")
            return
        self.homing_phase = "search"

    def _set_home_here(self) -> None:
        shift = self.home_offset - self.axis.actual
        self.axis.shift(shift)
        self.encoder_offset += shift
        self.homing_phase = "done"
        self.homing_attained = True
        self._event("homing", f"homed: position actual = {self.home_offset}")

    def _homing_step(self, dt: float) -> None:
        method = self.homing_method
        sign = -1.0 if method == 17 else 1.0
        acc = float(self.homing_acceleration) or self.params.amax
        if self.homing_phase == "search":
            self.axis.velocity_step(sign * self.homing_speed_switch, acc, dt)
            if self._switch_active(method):
                self.homing_phase = "release"
        elif self.homing_phase == "release":
            self.axis.velocity_step(-sign * self.homing_speed_zero, acc, dt)
            if not self._switch_active(method):
                self.axis.velocity = 0.0
                self.axis.demand = self.axis.actual
                self._set_home_here()
        else:
            self.axis.hold(dt)

    def _physical(self) -> float:
        return self.axis.actual - self.encoder_offset

    def _switch_active(self, method: int) -> bool:
        x = self._physical()
        if method == 17:
            return self.params.neg_switch is not None and x <= self.params.neg_switch
        return self.params.pos_switch is not None and x >= self.params.pos_switch

    # --- motion ----------------------------------------------------------------------------------
    def _pos_now(self) -> int:
        return int(round(self.axis.actual))

    def _clamp(self, target: float) -> float:
        lo, hi = self.limit_min, self.limit_max
        if lo < hi:
            if target < lo:
                self.limit_active = True
                return float(lo)
            if target > hi:
                self.limit_active = True
                return float(hi)
        self.limit_active = False
        return target

    def _integrate(self, dt: float) -> None:
        state = self.state
        if state is _OE and self.slow_down is None and self.mode_display == 8:
            self._csp_step(dt)
            return
        axis = self.axis
        self.motion_time += dt
        if state is State.OPERATION_ENABLED and self.slow_down is not None:
            if axis.stop_step(float(self.profile_deceleration), dt):
                self._take(*self.slow_down)
                self.slow_down = None
        elif state is State.OPERATION_ENABLED:
            mode = self.mode_display
            if mode == 1:
                if self.pp_active and not self.controlword & c.CW_BIT_HALT:
                    if axis.profile_step(self.pp_target, float(self.profile_velocity),
                                         float(self.profile_acceleration), float(self.profile_deceleration), dt):
                        self.pp_active = False
                        self.pp_reached = True
                elif self.controlword & c.CW_BIT_HALT:
                    axis.stop_step(float(self.profile_deceleration), dt)
                else:
                    axis.hold(dt)
            elif mode == 6:
                self._homing_step(dt)
            else:
                axis.hold(dt)
            self._check_following_error()
        elif state is State.QUICK_STOP_ACTIVE:
            ramp = c.quick_stop_ramp(self.quick_stop_option)
            decel = {"profile": float(self.profile_deceleration), "none": 0.0}.get(
                ramp, float(self.quick_stop_deceleration))
            if axis.stop_step(decel, dt) and not c.quick_stop_stays(self.quick_stop_option):
                self.state, t12 = c.on_quick_stop_complete(state, self.quick_stop_option)
                if t12 is not None:
                    self._event("402", c.transition_text(t12))
                    axis.freeze()
        elif state is State.FAULT_REACTION_ACTIVE:
            # 0x605E: 0 torque off at once, 1 the slow-down ramp (0x6084), 2-4 the quick-stop ramp (0x6085)
            option = int(self.fault_reaction_option)
            decel = 0.0 if option == 0 else float(
                self.profile_deceleration if option == 1 else self.quick_stop_deceleration)
            if axis.stop_step(decel, dt):
                self.state, t14 = c.on_fault_reaction_complete(state)
                self._event("402", c.transition_text(t14))  # type: ignore[arg-type]  # from FAULT_REACTION_ACTIVE: one
                axis.freeze()
        else:
            axis.freeze()
        self._update_outputs()

    def _csp_step(self, dt: float) -> None:
        """One interpolation period in OPERATION ENABLED, CSP: the target clamped to the software limits,
        the axis's CSP step, the following-error watch and the outputs. The one code path of every
        SYNC in CSP, whichever way the RPDOs were latched."""
        self.motion_time += dt
        self.axis.csp_step(self._clamp(float(self.target_position)), dt)
        self._check_following_error()
        self._update_outputs()

    def _check_following_error(self) -> None:
        window = self.following_error_window
        fe = self.axis.demand - self.axis.actual
        if window != 0xFFFFFFFF and abs(fe) > window:
            if self.fe_since is None:
                self.fe_since = self.motion_time
            elif self.motion_time - self.fe_since >= self.following_error_timeout_ms / 1000.0 - 1e-9:
                self.fault(p.EMCY_FOLLOWING_ERROR, p.ERR_REG_MANUFACTURER,
                           data=struct.pack("<i", int(fe))[:4])
        else:
            self.fe_since = None

    def _update_outputs(self) -> None:
        """The objects the drive reports (positions, velocity, following error, torque, digital inputs,
        statusword) from its axis and state; in CSP the statusword of the few bit sets it takes, memoised."""
        axis = self.axis
        pos = int(round(axis.actual))
        demand = int(round(axis.demand))
        self.position_actual = pos
        self.position_demand = demand
        self.velocity_actual = int(axis.velocity)
        self.following_error = demand - pos
        amax = self.params.amax
        if amax:
            tq = int(1000.0 * axis.accel / amax)
            self.torque_actual = -3000 if tq < -3000 else (3000 if tq > 3000 else tq)
        else:
            self.torque_actual = 0
        x = axis.actual - self.encoder_offset
        prm = self.params
        di = 0
        if prm.neg_switch is not None and x <= prm.neg_switch:
            di |= _DI_NEG
        if prm.pos_switch is not None and x >= prm.pos_switch:
            di |= _DI_POS
        self.digital_inputs = di
        if self.state is _OE and self.mode_display == 8:
            self.statusword = self._csp_statusword(pos)
            return
        extra = c.SW_VOLTAGE_ENABLED | c.SW_REMOTE
        state = self.state
        if self.error_register & ~p.ERR_REG_GENERIC and state is not State.FAULT:
            extra |= c.SW_WARNING
        if self.limit_active:
            extra |= c.SW_INTERNAL_LIMIT
        if state is State.OPERATION_ENABLED:   # CSP (mode 8): `_csp_statusword`
            mode = self.mode_display
            if mode == 1:
                if self.pp_ack:
                    extra |= c.SW_PP_SETPOINT_ACK
                if (self.pp_reached and abs(self.pp_target - pos) <= self.position_window
                        or not self.pp_active and self.pp_reached):
                    extra |= c.SW_TARGET_REACHED
                if self.fe_since is not None:
                    extra |= c.SW_PP_FOLLOWING_ERROR
            elif mode == 6:
                if self.homing_attained:
                    extra |= c.SW_HOMING_ATTAINED | c.SW_HOMING_TARGET_REACHED
                if self.homing_error:
                    extra |= c.SW_HOMING_ERROR | c.SW_HOMING_TARGET_REACHED
        elif state is State.QUICK_STOP_ACTIVE and axis.velocity == 0.0:
            extra |= c.SW_TARGET_REACHED
        self.statusword = c.encode_statusword(state, extra)

    def _csp_statusword(self, pos: int) -> int:
        """The statusword in OPERATION ENABLED, CSP: memoised per set of extra bits (a handful)."""
        extra = _CSP_EXTRA
        if self.error_register & _NOT_GENERIC:
            extra |= _SW_WARNING
        if self.limit_active:
            extra |= _SW_INTERNAL_LIMIT
        if self.fe_since is not None:
            extra |= _SW_CSP_FE
        if abs(self.target_position - pos) <= self.position_window:
            extra |= _SW_TARGET_REACHED
        word = _OE_STATUSWORD.get(extra)
        if word is None:
            word = _OE_STATUSWORD[extra] = c.encode_statusword(_OE, extra)
        return word
