<!--
  SMPL-topology humanoid of this project (Z up, facing +X, left = +Y).

  Written for this project from the public PHC+ code and the PULSE paper (see
  docs/humanoid.md): 24 bodies with the SMPL joint names in simulation (depth-first) order,
  the neutral-body (beta = 0) joint offsets, capsule limbs from 20 % to 80 % of each bone
  (45 % to 55 % for Torso/Spine/Chest), boxes for pelvis, feet, head and hands. Masses are the
  PHC+ per-body masses scaled by 1.07 to a generic 67.8 kg adult. Every non-root body has three
  hinges about its local x, y, z axes (applied in that order, R = Rx Ry Rz), rest pose = T-pose.
  PD gains per joint group as in PHC+ (kp / kd), armature 0.02, 500 N m torque limit.
-->
<mujoco model="smpl_humanoid">
  <compiler angle="degree" inertiafromgeom="true"/>
  <option timestep="0.008333333333333333" gravity="0 0 -9.81"/>

  <default>
    <joint type="hinge" armature="0.02" damping="0" stiffness="0" limited="false"/>
    <geom friction="1 0.005 0.0001" rgba="0.8 0.6 0.4 1"/>
    <position forcelimited="true" forcerange="-500 500"/>
    <default class="leg"><position kp="800" kv="80"/></default>
    <default class="toe"><position kp="500" kv="50"/></default>
    <default class="spine"><position kp="1000" kv="100"/></default>
    <default class="upper"><position kp="500" kv="50"/></default>
    <default class="hand"><position kp="300" kv="30"/></default>
  </default>

  <worldbody>
    <geom name="floor" type="plane" size="50 50 0.5" rgba="0.35 0.4 0.45 1"/>
    <body name="Pelvis" pos="0 0 0.95">
      <freejoint name="Pelvis"/>
      <geom name="Pelvis" type="box" pos="0 0 0" size="0.083 0.107 0.072" mass="5.478"/>
      <body name="L_Hip" pos="-0.007 0.07 -0.091">
        <joint name="L_Hip_x" axis="1 0 0"/>
        <joint name="L_Hip_y" axis="0 1 0"/>
        <joint name="L_Hip_z" axis="0 0 1"/>
        <geom name="L_Hip" type="capsule" fromto="-0.001 0.0068 -0.075 -0.004 0.0272 -0.3" size="0.062" mass="7.993"/>
        <body name="L_Knee" pos="-0.005 0.034 -0.375">
          <joint name="L_Knee_x" axis="1 0 0"/>
          <joint name="L_Knee_y" axis="0 1 0"/>
          <joint name="L_Knee_z" axis="0 0 1"/>
          <geom name="L_Knee" type="capsule" fromto="-0.0088 -0.0028 -0.0796 -0.0352 -0.0112 -0.3184" size="0.054" mass="3.799"/>
          <body name="L_Ankle" pos="-0.044 -0.014 -0.398">
            <joint name="L_Ankle_x" axis="1 0 0"/>
            <joint name="L_Ankle_y" axis="0 1 0"/>
            <joint name="L_Ankle_z" axis="0 0 1"/>
            <geom name="L_Ankle" type="box" pos="0.045 0 -0.04" size="0.085 0.048 0.046" mass="1.626"/>
            <body name="L_Toe" pos="0.119 0.026 -0.056">
              <joint name="L_Toe_x" axis="1 0 0"/>
              <joint name="L_Toe_y" axis="0 1 0"/>
              <joint name="L_Toe_z" axis="0 0 1"/>
              <geom name="L_Toe" type="box" pos="0.025 0 -0.01" size="0.05 0.048 0.02" mass="0.407"/>
            </body>
          </body>
        </body>
      </body>
      <body name="R_Hip" pos="-0.004 -0.068 -0.091">
        <joint name="R_Hip_x" axis="1 0 0"/>
        <joint name="R_Hip_y" axis="0 1 0"/>
        <joint name="R_Hip_z" axis="0 0 1"/>
        <geom name="R_Hip" type="capsule" fromto="-0.0018 -0.0076 -0.0766 -0.0072 -0.0304 -0.3064" size="0.061" mass="7.854"/>
        <body name="R_Knee" pos="-0.009 -0.038 -0.383">
          <joint name="R_Knee_x" axis="1 0 0"/>
          <joint name="R_Knee_y" axis="0 1 0"/>
          <joint name="R_Knee_z" axis="0 0 1"/>
          <geom name="R_Knee" type="capsule" fromto="-0.0084 0.0032 -0.0796 -0.0336 0.0128 -0.3184" size="0.054" mass="3.799"/>
          <body name="R_Ankle" pos="-0.042 0.016 -0.398">
            <joint name="R_Ankle_x" axis="1 0 0"/>
            <joint name="R_Ankle_y" axis="0 1 0"/>
            <joint name="R_Ankle_z" axis="0 0 1"/>
            <geom name="R_Ankle" type="box" pos="0.045 0 -0.03" size="0.087 0.048 0.048" mass="1.712"/>
            <body name="R_Toe" pos="0.123 -0.025 -0.048">
              <joint name="R_Toe_x" axis="1 0 0"/>
              <joint name="R_Toe_y" axis="0 1 0"/>
              <joint name="R_Toe_z" axis="0 0 1"/>
              <geom name="R_Toe" type="box" pos="0.025 0 -0.008" size="0.049 0.048 0.022" mass="0.439"/>
            </body>
          </body>
        </body>
      </body>
      <body name="Torso" pos="-0.027 -0.003 0.109">
        <joint name="Torso_x" axis="1 0 0"/>
        <joint name="Torso_y" axis="0 1 0"/>
        <joint name="Torso_z" axis="0 0 1"/>
        <geom name="Torso" type="capsule" fromto="0.00045 0.0027 0.06075 0.00055 0.0033 0.07425" size="0.077" mass="4.708"/>
        <body name="Spine" pos="0.001 0.006 0.135">
          <joint name="Spine_x" axis="1 0 0"/>
          <joint name="Spine_y" axis="0 1 0"/>
          <joint name="Spine_z" axis="0 0 1"/>
          <geom name="Spine" type="capsule" fromto="0.01125 0.0009 0.02385 0.01375 0.0011 0.02915" size="0.076" mass="4.162"/>
          <body name="Chest" pos="0.025 0.002 0.053">
            <joint name="Chest_x" axis="1 0 0"/>
            <joint name="Chest_y" axis="0 1 0"/>
            <joint name="Chest_z" axis="0 0 1"/>
            <geom name="Chest" type="capsule" fromto="-0.01935 -0.00135 0.0963 -0.02365 -0.00165 0.1177" size="0.1" mass="10.272"/>
            <body name="Neck" pos="-0.043 -0.003 0.214">
              <joint name="Neck_x" axis="1 0 0"/>
              <joint name="Neck_y" axis="0 1 0"/>
              <joint name="Neck_z" axis="0 0 1"/>
              <geom name="Neck" type="capsule" fromto="0.0102 0.001 0.013 0.0408 0.004 0.052" size="0.044" mass="0.685"/>
              <body name="Head" pos="0.051 0.005 0.065">
                <joint name="Head_x" axis="1 0 0"/>
                <joint name="Head_y" axis="0 1 0"/>
                <joint name="Head_z" axis="0 0 1"/>
                <geom name="Head" type="box" pos="0.02 0 0.1" size="0.076 0.061 0.115" mass="4.548"/>
              </body>
            </body>
            <body name="L_Thorax" pos="-0.034 0.079 0.122">
              <joint name="L_Thorax_x" axis="1 0 0"/>
              <joint name="L_Thorax_y" axis="0 1 0"/>
              <joint name="L_Thorax_z" axis="0 0 1"/>
              <geom name="L_Thorax" type="capsule" fromto="-0.0018 0.0182 0.0062 -0.0072 0.0728 0.0248" size="0.052" mass="1.166"/>
              <body name="L_Shoulder" pos="-0.009 0.091 0.031">
                <joint name="L_Shoulder_x" axis="1 0 0"/>
                <joint name="L_Shoulder_y" axis="0 1 0"/>
                <joint name="L_Shoulder_z" axis="0 0 1"/>
                <geom name="L_Shoulder" type="capsule" fromto="-0.0056 0.052 -0.0026 -0.0224 0.208 -0.0104" size="0.052" mass="2.033"/>
                <body name="L_Elbow" pos="-0.028 0.26 -0.013">
                  <joint name="L_Elbow_x" axis="1 0 0"/>
                  <joint name="L_Elbow_y" axis="0 1 0"/>
                  <joint name="L_Elbow_z" axis="0 0 1"/>
                  <geom name="L_Elbow" type="capsule" fromto="-0.0002 0.0498 0.0018 -0.0008 0.1992 0.0072" size="0.041" mass="1.124"/>
                  <body name="L_Wrist" pos="-0.001 0.249 0.009">
                    <joint name="L_Wrist_x" axis="1 0 0"/>
                    <joint name="L_Wrist_y" axis="0 1 0"/>
                    <joint name="L_Wrist_z" axis="0 0 1"/>
                    <geom name="L_Wrist" type="capsule" fromto="-0.003 0.0168 -0.0016 -0.012 0.0672 -0.0064" size="0.032" mass="0.321"/>
                    <body name="L_Hand" pos="-0.015 0.084 -0.008">
                      <joint name="L_Hand_x" axis="1 0 0"/>
                      <joint name="L_Hand_y" axis="0 1 0"/>
                      <joint name="L_Hand_z" axis="0 0 1"/>
                      <geom name="L_Hand" type="box" pos="0 0.055 0" size="0.054 0.059 0.016" mass="0.428"/>
                    </body>
                  </body>
                </body>
              </body>
            </body>
            <body name="R_Thorax" pos="-0.039 -0.082 0.119">
              <joint name="R_Thorax_x" axis="1 0 0"/>
              <joint name="R_Thorax_y" axis="0 1 0"/>
              <joint name="R_Thorax_z" axis="0 0 1"/>
              <geom name="R_Thorax" type="capsule" fromto="-0.0018 -0.0192 0.0066 -0.0072 -0.0768 0.0264" size="0.051" mass="1.134"/>
              <body name="R_Shoulder" pos="-0.009 -0.096 0.033">
                <joint name="R_Shoulder_x" axis="1 0 0"/>
                <joint name="R_Shoulder_y" axis="0 1 0"/>
                <joint name="R_Shoulder_z" axis="0 0 1"/>
                <geom name="R_Shoulder" type="capsule" fromto="-0.0042 -0.0508 -0.0026 -0.0168 -0.2032 -0.0104" size="0.053" mass="2.119"/>
                <body name="R_Elbow" pos="-0.021 -0.254 -0.013">
                  <joint name="R_Elbow_x" axis="1 0 0"/>
                  <joint name="R_Elbow_y" axis="0 1 0"/>
                  <joint name="R_Elbow_z" axis="0 0 1"/>
                  <geom name="R_Elbow" type="capsule" fromto="-0.0012 -0.051 0.0016 -0.0048 -0.204 0.0064" size="0.041" mass="1.166"/>
                  <body name="R_Wrist" pos="-0.006 -0.255 0.008">
                    <joint name="R_Wrist_x" axis="1 0 0"/>
                    <joint name="R_Wrist_y" axis="0 1 0"/>
                    <joint name="R_Wrist_z" axis="0 0 1"/>
                    <geom name="R_Wrist" type="capsule" fromto="-0.002 -0.017 -0.0012 -0.008 -0.068 -0.0048" size="0.033" mass="0.342"/>
                    <body name="R_Hand" pos="-0.01 -0.085 -0.006">
                      <joint name="R_Hand_x" axis="1 0 0"/>
                      <joint name="R_Hand_y" axis="0 1 0"/>
                      <joint name="R_Hand_z" axis="0 0 1"/>
                      <geom name="R_Hand" type="box" pos="0 -0.055 0" size="0.055 0.057 0.016" mass="0.439"/>
                    </body>
                  </body>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>  </worldbody>

  <contact>
    <exclude body1="Torso" body2="Chest"/>
    <exclude body1="Head" body2="Chest"/>
    <exclude body1="R_Knee" body2="R_Toe"/>
    <exclude body1="R_Knee" body2="L_Ankle"/>
    <exclude body1="R_Knee" body2="L_Toe"/>
    <exclude body1="L_Knee" body2="L_Toe"/>
    <exclude body1="L_Knee" body2="R_Ankle"/>
    <exclude body1="L_Knee" body2="R_Toe"/>
    <exclude body1="L_Shoulder" body2="Chest"/>
    <exclude body1="R_Shoulder" body2="Chest"/>
  </contact>

  <actuator>
    <position name="L_Hip_x" joint="L_Hip_x" class="leg"/>
    <position name="L_Hip_y" joint="L_Hip_y" class="leg"/>
    <position name="L_Hip_z" joint="L_Hip_z" class="leg"/>
    <position name="L_Knee_x" joint="L_Knee_x" class="leg"/>
    <position name="L_Knee_y" joint="L_Knee_y" class="leg"/>
    <position name="L_Knee_z" joint="L_Knee_z" class="leg"/>
    <position name="L_Ankle_x" joint="L_Ankle_x" class="leg"/>
    <position name="L_Ankle_y" joint="L_Ankle_y" class="leg"/>
    <position name="L_Ankle_z" joint="L_Ankle_z" class="leg"/>
    <position name="L_Toe_x" joint="L_Toe_x" class="toe"/>
    <position name="L_Toe_y" joint="L_Toe_y" class="toe"/>
    <position name="L_Toe_z" joint="L_Toe_z" class="toe"/>
    <position name="R_Hip_x" joint="R_Hip_x" class="leg"/>
    <position name="R_Hip_y" joint="R_Hip_y" class="leg"/>
    <position name="R_Hip_z" joint="R_Hip_z" class="leg"/>
    <position name="R_Knee_x" joint="R_Knee_x" class="leg"/>
    <position name="R_Knee_y" joint="R_Knee_y" class="leg"/>
    <position name="R_Knee_z" joint="R_Knee_z" class="leg"/>
    <position name="R_Ankle_x" joint="R_Ankle_x" class="leg"/>
    <position name="R_Ankle_y" joint="R_Ankle_y" class="leg"/>
    <position name="R_Ankle_z" joint="R_Ankle_z" class="leg"/>
    <position name="R_Toe_x" joint="R_Toe_x" class="toe"/>
    <position name="R_Toe_y" joint="R_Toe_y" class="toe"/>
    <position name="R_Toe_z" joint="R_Toe_z" class="toe"/>
    <position name="Torso_x" joint="Torso_x" class="spine"/>
    <position name="Torso_y" joint="Torso_y" class="spine"/>
    <position name="Torso_z" joint="Torso_z" class="spine"/>
    <position name="Spine_x" joint="Spine_x" class="spine"/>
    <position name="Spine_y" joint="Spine_y" class="spine"/>
    <position name="Spine_z" joint="Spine_z" class="spine"/>
    <position name="Chest_x" joint="Chest_x" class="spine"/>
    <position name="Chest_y" joint="Chest_y" class="spine"/>
    <position name="Chest_z" joint="Chest_z" class="spine"/>
    <position name="Neck_x" joint="Neck_x" class="upper"/>
    <position name="Neck_y" joint="Neck_y" class="upper"/>
    <position name="Neck_z" joint="Neck_z" class="upper"/>
    <position name="Head_x" joint="Head_x" class="upper"/>
    <position name="Head_y" joint="Head_y" class="upper"/>
    <position name="Head_z" joint="Head_z" class="upper"/>
    <position name="L_Thorax_x" joint="L_Thorax_x" class="upper"/>
    <position name="L_Thorax_y" joint="L_Thorax_y" class="upper"/>
    <position name="L_Thorax_z" joint="L_Thorax_z" class="upper"/>
    <position name="L_Shoulder_x" joint="L_Shoulder_x" class="upper"/>
    <position name="L_Shoulder_y" joint="L_Shoulder_y" class="upper"/>
    <position name="L_Shoulder_z" joint="L_Shoulder_z" class="upper"/>
    <position name="L_Elbow_x" joint="L_Elbow_x" class="upper"/>
    <position name="L_Elbow_y" joint="L_Elbow_y" class="upper"/>
    <position name="L_Elbow_z" joint="L_Elbow_z" class="upper"/>
    <position name="L_Wrist_x" joint="L_Wrist_x" class="hand"/>
    <position name="L_Wrist_y" joint="L_Wrist_y" class="hand"/>
    <position name="L_Wrist_z" joint="L_Wrist_z" class="hand"/>
    <position name="L_Hand_x" joint="L_Hand_x" class="hand"/>
    <position name="L_Hand_y" joint="L_Hand_y" class="hand"/>
    <position name="L_Hand_z" joint="L_Hand_z" class="hand"/>
    <position name="R_Thorax_x" joint="R_Thorax_x" class="upper"/>
    <position name="R_Thorax_y" joint="R_Thorax_y" class="upper"/>
    <position name="R_Thorax_z" joint="R_Thorax_z" class="upper"/>
    <position name="R_Shoulder_x" joint="R_Shoulder_x" class="upper"/>
    <position name="R_Shoulder_y" joint="R_Shoulder_y" class="upper"/>
    <position name="R_Shoulder_z" joint="R_Shoulder_z" class="upper"/>
    <position name="R_Elbow_x" joint="R_Elbow_x" class="upper"/>
    <position name="R_Elbow_y" joint="R_Elbow_y" class="upper"/>
    <position name="R_Elbow_z" joint="R_Elbow_z" class="upper"/>
    <position name="R_Wrist_x" joint="R_Wrist_x" class="hand"/>
    <position name="R_Wrist_y" joint="R_Wrist_y" class="hand"/>
    <position name="R_Wrist_z" joint="R_Wrist_z" class="hand"/>
    <position name="R_Hand_x" joint="R_Hand_x" class="hand"/>
    <position name="R_Hand_y" joint="R_Hand_y" class="hand"/>
    <position name="R_Hand_z" joint="R_Hand_z" class="hand"/>  </actuator>
</mujoco>
